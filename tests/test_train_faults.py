"""Faults a cluster does to a run, on the toy doubles: a second writer, a stale lock, damaged
checkpoints, missing RNG state, a refused resume, an extension, unwritable folders, a diverged
model competing for ``best``, a NaN streak. (The exact-resume faults use the real model:
test_resume_exact_fg2.py.)"""

import json
import multiprocessing as mp
import os
import shutil
import signal
import socket

import pytest
from _train_toy import ROOT, make_trainer

from geosem.train.checkpoint import CheckpointError, find_resumable, load_checkpoint, write_checksums
from geosem.train.fit import fit
from geosem.train.loop import BadStepLimit, better_validation
from geosem.train.runlock import RunDirLocked, RunLock
from geosem.train.state import RunState
from geosem.train.toy import ToyModel

TOY = ["data.dataset=toy", "model.backend=toy", "train.val_every=-1", "train.global_batch=40",
       "train.lr=0.01", "run.deterministic=true"]


def _cli(run_dir, *extra, resume="auto", more=()):
    from geosem.cli import main

    args = ["train", "--config", str(ROOT / "configs" / "tiny.yaml"), "--run-dir", str(run_dir), *more]
    if resume:
        args += ["--resume", resume]
    return main(args + TOY + list(extra))


def _steps(run_dir):
    return [p.name for p in sorted((run_dir / "checkpoints").glob("step_*"))]


# ---- one writer per run dir ---------------------------------------------------------------------
def _hold_lock(run_dir, locked, done):
    with RunLock(run_dir):
        locked.set()
        done.wait(60)


def test_second_writer_is_refused_naming_the_holder(tmp_path, capsys):
    ctx = mp.get_context("fork")
    locked, done = ctx.Event(), ctx.Event()
    holder = ctx.Process(target=_hold_lock, args=(tmp_path, locked, done))
    holder.start()
    try:
        assert locked.wait(30)
        assert _cli(tmp_path, "train.max_steps=1") == 2
    finally:
        done.set()
        holder.join()
    err = capsys.readouterr().err
    assert f"is in use by pid {holder.pid} on host {socket.gethostname()}" in err
    assert not (tmp_path / "config.yaml").exists()  # the refused run wrote nothing


def test_second_lock_in_the_same_process_is_refused(tmp_path):
    with RunLock(tmp_path), pytest.raises(RunDirLocked, match=f"pid {os.getpid()} .*this process"):
        RunLock(tmp_path).acquire()
    RunLock(tmp_path).acquire().release()  # free again


def _lock_and_die(run_dir):
    RunLock(run_dir).acquire()
    os.kill(os.getpid(), signal.SIGKILL)


def test_lock_of_a_killed_process_is_taken_over(tmp_path):
    proc = mp.get_context("fork").Process(target=_lock_and_die, args=(tmp_path,))
    proc.start()
    proc.join()
    assert proc.exitcode == -signal.SIGKILL
    assert json.loads((tmp_path / ".lock").read_text())["pid"] == proc.pid  # left behind
    with RunLock(tmp_path) as lock:
        assert lock.stale["pid"] == proc.pid
    assert (tmp_path / ".lock").read_text() == ""  # a clean release empties it


# ---- damaged checkpoints --------------------------------------------------------------------------
def _truncate(p):
    with open(p, "r+b") as f:
        f.truncate(os.path.getsize(p) // 2)


DAMAGE = {
    "model.safetensors truncated": (lambda c: _truncate(c / "model.safetensors"),
                                    r"model.safetensors: unreadable"),
    "optimizer.safetensors truncated": (lambda c: _truncate(c / "optimizer.safetensors"),
                                        r"optimizer.safetensors: unreadable"),
    "trainer.json missing": (lambda c: (c / "trainer.json").unlink(), r"missing trainer.json"),
    "trainer.json garbled": (lambda c: (c / "trainer.json").write_text("{\"global"),
                             r"trainer.json: unreadable"),
    "empty folder": (lambda c: [p.unlink() for p in c.iterdir()], r"missing model.safetensors, optimizer"),
}


@pytest.fixture(scope="module")
def three_checkpoints(tmp_path_factory):
    run = tmp_path_factory.mktemp("run")
    assert _cli(run, "train.max_steps=3", "train.ckpt_every=1", "train.keep_last=3", resume=None) == 0
    return run


@pytest.mark.parametrize("case", sorted(DAMAGE))
def test_resume_auto_skips_a_damaged_latest_checkpoint(tmp_path, three_checkpoints, case):
    run = tmp_path / "run"
    shutil.copytree(three_checkpoints, run)
    damage, message = DAMAGE[case]
    damage(run / "checkpoints" / "step_00000003")
    with pytest.raises(CheckpointError, match=message):
        load_checkpoint(run / "checkpoints" / "step_00000003")
    found, skipped = find_resumable(run)
    assert found.name == "step_00000002" and len(skipped) == 1 and "step_00000003" in skipped[0]


def test_resume_auto_falls_back_warns_and_finishes(tmp_path, three_checkpoints):
    run = tmp_path / "run"
    shutil.copytree(three_checkpoints, run)
    _truncate(run / "checkpoints" / "step_00000003" / "model.safetensors")
    assert _cli(run, "train.max_steps=3", "train.ckpt_every=1", "train.keep_last=3") == 0
    log = (run / "train.log").read_text()
    assert "skipped a damaged checkpoint" in log and "step_00000003/model.safetensors" in log
    assert "resumed " + str(run / "checkpoints" / "step_00000002") in log
    assert "moved the damaged step_00000003 aside to .step_00000003.damaged-" in log
    assert load_checkpoint(run / "checkpoints" / "step_00000003")["trainer"]["global_step"] == 3
    assert len(list((run / "checkpoints").glob(".step_00000003.damaged-*"))) == 1


def test_a_skipped_damaged_checkpoint_does_not_rotate_good_ones_away(tmp_path, three_checkpoints):
    """keep_last=2, step 3 damaged, resumed from 2, next save at 4: the rotation must keep 2 and 4,
    not the damaged 3 and 4 (a fault campaign lost every loadable checkpoint that way)."""
    run = tmp_path / "run"
    shutil.copytree(three_checkpoints, run)
    _truncate(run / "checkpoints" / "step_00000003" / "model.safetensors")
    assert _cli(run, "train.max_steps=4", "train.ckpt_every=2", "train.keep_last=2", more=["--extend"]) == 0
    assert _steps(run) == ["step_00000002", "step_00000004"]


def test_leftovers_of_interrupted_saves_are_cleaned_and_a_half_replaced_checkpoint_restored(
        tmp_path, three_checkpoints):
    run = tmp_path / "run"
    shutil.copytree(three_checkpoints, run)
    ck = run / "checkpoints"
    (ck / "step_00000003").rename(ck / ".step_00000003.old-node7-4242")  # killed between two renames
    (ck / ".step_00000004.tmp-node7-4242").mkdir()  # killed inside a save
    assert _cli(run, "train.max_steps=3", "train.ckpt_every=1", "train.keep_last=3") == 0
    log = (run / "train.log").read_text()
    assert "restored step_00000003 from .step_00000003.old-node7-4242" in log
    assert "removed .step_00000004.tmp-node7-4242" in log and "resumed " + str(ck / "step_00000003") in log
    assert sorted(p.name for p in ck.iterdir() if p.name.startswith(".")) == []


def test_no_loadable_checkpoint_is_a_clear_error(tmp_path, three_checkpoints, capsys):
    run = tmp_path / "run"
    shutil.copytree(three_checkpoints, run)
    for c in (run / "checkpoints").glob("step_*"):
        (c / "trainer.json").unlink()
    assert _cli(run, "train.max_steps=3") == 2
    err = capsys.readouterr().err
    assert "no checkpoint of" in err and err.count("missing trainer.json") == 3 and "Traceback" not in err


def test_missing_rng_state_is_refused_when_deterministic_and_warned_otherwise(tmp_path, three_checkpoints):
    run = tmp_path / "run"
    shutil.copytree(three_checkpoints, run)
    for f in (run / "checkpoints" / "step_00000003").glob("rng_rank0.*"):
        f.unlink()
    assert find_resumable(run, need_rng=True)[0].name == "step_00000002"  # deterministic: skipped
    latest = run / "checkpoints" / "step_00000003"
    with pytest.raises(CheckpointError, match="no RNG state.*run.deterministic=true"):
        make_trainer(run, *TOY, "train.max_steps=3", resume=latest)
    cfg = latest / "config.yaml"
    cfg.write_text(cfg.read_text().replace("deterministic: true", "deterministic: false"))
    write_checksums(latest)  # an edited checkpoint, sealed again (else its changed config.yaml is damage)
    tr = make_trainer(run, *TOY, "train.max_steps=3", "run.deterministic=false", resume=latest)
    assert tr.state.global_step == 3
    assert "has no RNG state (rng_rank*.json / .safetensors): continuing with fresh RNG streams" in (
        run / "train.log").read_text()


# ---- the run dir's record --------------------------------------------------------------------------
def test_refused_resume_leaves_the_run_dir_untouched(tmp_path, three_checkpoints, capsys):
    run = tmp_path / "run"
    shutil.copytree(three_checkpoints, run)
    before = {f: (run / f).read_bytes() for f in ("config.yaml", "train.log", "git_revision.txt")}
    assert _cli(run, "train.max_steps=3", "train.lr=0.5") == 2
    assert "train.lr: 0.01 -> 0.5" in capsys.readouterr().err
    assert {f: (run / f).read_bytes() for f in before} == before


def test_extend_needs_the_flag_and_a_constant_schedule(tmp_path, three_checkpoints, capsys):
    run = tmp_path / "run"
    shutil.copytree(three_checkpoints, run)
    assert _cli(run, "train.max_steps=5") == 2
    assert "pass --extend" in capsys.readouterr().err
    assert _cli(run, "train.max_steps=5", "train.lr_schedule=cosine", more=["--extend"]) == 2
    assert _cli(run, "train.max_steps=5", more=["--extend"]) == 0
    log = (run / "train.log").read_text()
    assert "--extend: the run goes on past its planned end: train.max_steps: 3 -> 5" in log
    assert _steps(run)[-1] == "step_00000005"


# ---- pre-flight -------------------------------------------------------------------------------------
def test_unwritable_checkpoints_folder_stops_before_step_one(tmp_path, capsys):
    (tmp_path / "checkpoints").write_text("not a folder")  # fails for root too, unlike chmod
    assert _cli(tmp_path, "train.max_steps=2", resume=None) == 2
    err = capsys.readouterr().err
    assert f"cannot write into {tmp_path / 'checkpoints'}" in err and "Traceback" not in err
    assert not (tmp_path / "train.log").exists()


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_run_dir_is_a_clean_error(tmp_path, capsys):
    (tmp_path / "ro").mkdir(mode=0o555)
    assert _cli(tmp_path / "ro" / "run", "train.max_steps=1", resume=None) == 2
    assert "cannot write into" in capsys.readouterr().err


def test_run_dir_that_cannot_be_created_is_a_clean_error(tmp_path, capsys):
    (tmp_path / "file").write_text("")
    assert _cli(tmp_path / "file" / "run", "train.max_steps=1", resume=None) == 2
    err = capsys.readouterr().err
    assert "geosem train: error:" in err and "Traceback" not in err


# ---- best and the last good checkpoint -----------------------------------------------------------
def test_all_failed_validation_never_becomes_best():
    healthy = RunState(best_val=13.74, best_step=10, best_failed=0)
    diverged = {"loc_mean_m": 12.54, "n_failed": 12, "n_samples": 12}
    assert not better_validation(diverged, healthy)
    assert not better_validation(diverged, RunState())  # not even the first one
    some_failed = {"loc_mean_m": 1.0, "n_failed": 1, "n_samples": 12}
    assert not better_validation(some_failed, healthy)  # fewer failed solves first
    assert better_validation({"loc_mean_m": 13.0, "n_failed": 0, "n_samples": 12}, healthy)
    assert not better_validation({"loc_mean_m": float("nan"), "n_failed": 0, "n_samples": 0}, RunState())


class NaNFrom(ToyModel):
    def __init__(self, first_bad_call):
        super().__init__()
        self.n, self.first = 0, first_bad_call

    def loss(self, pred, batch):
        out = super().loss(pred, batch)
        self.n += 1
        if self.n >= self.first:
            out["total"] = out["total"] * float("nan")
        return out


def test_bad_step_limit_names_a_kept_checkpoint_saved_before_the_streak(tmp_path):
    tr = make_trainer(tmp_path, *TOY, "train.max_steps=12", "train.ckpt_every=1", "train.keep_last=2",
                      "train.max_bad_steps=5", model=NaNFrom(4))
    with pytest.raises(BadStepLimit, match=r"last good checkpoint \(saved after a finite step\) is .*03"):
        fit(tr)
    assert _steps(tmp_path) == ["step_00000003", "step_00000006", "step_00000007"]  # kept past keep_last
    assert load_checkpoint(tmp_path / "checkpoints" / "step_00000003")["trainer"]["bad_consecutive"] == 0


# ---- side paths after a skipped step (real tiny GS-FG^2: it has the descriptors images show) ----
def test_image_step_that_is_skipped_does_not_crash_the_run(tmp_path):
    import torch

    from geosem.config import load_config
    from geosem.train import build
    from geosem.train.loop import Trainer
    from geosem.train.runlog import setup_text_log

    cfg = load_config(ROOT / "configs" / "tiny.yaml", ["train.max_steps=4", "train.image_every=3",
                                                        "train.val_every=4", "train.log_every=1"])
    model = build.build_model(cfg)
    forward, calls = model.forward, []

    def nan_at_step_3(batch):
        pred = forward(batch)
        calls.append(1)
        if len(calls) == 3:
            pred = {k: v * float("nan") if torch.is_tensor(v) and v.is_floating_point() else v
                    for k, v in pred.items()}
        return pred

    model.forward = nan_at_step_3
    setup_text_log(tmp_path, True)
    tr = Trainer(cfg, tmp_path, model=model)
    assert fit(tr) == 0 and tr.state.bad_total == 1 and tr.state.global_step == 4
    log = (tmp_path / "train.log").read_text()
    assert "step 3 skipped: non-finite" in log and "images of step 3 not logged: the step was skipped" in log
    assert "new best checkpoint" in log  # validation and checkpoints go on


# ---- eval -------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def toy_checkpoint(tmp_path_factory):
    run = tmp_path_factory.mktemp("evalrun")
    assert _cli(run, "train.max_steps=1", resume=None) == 0
    return run / "checkpoints" / "step_00000001"


def _eval(ckpt, out, *extra):
    from geosem.cli import main

    return main(["eval", "--checkpoint", str(ckpt), "--out", str(out), "--ransac", "off", *extra])


def test_eval_metrics_are_strict_json(tmp_path, toy_checkpoint):
    from geosem.train.metrics import strict_json

    loaded = json.loads(strict_json({"a": float("nan"), "b": [float("inf"), 1.0]}))
    assert loaded == {"a": None, "b": [None, 1.0]}
    assert _eval(toy_checkpoint, tmp_path / "eval") == 0

    def refuse(const):
        raise AssertionError(f"non-standard JSON constant {const}")

    for f in (tmp_path / "eval").rglob("metrics.json"):
        json.loads(f.read_text(), parse_constant=refuse)


def test_eval_on_an_empty_split_is_an_error(tmp_path, toy_checkpoint, monkeypatch, capsys):
    from geosem.train import build

    monkeypatch.setattr(build, "build_dataset", lambda cfg, split: [])
    assert _eval(toy_checkpoint, tmp_path / "eval") == 2
    assert "split of" in capsys.readouterr().err and not (tmp_path / "eval" / "metrics.json").exists()


def test_eval_of_a_damaged_checkpoint_is_a_clean_error(tmp_path, toy_checkpoint, capsys):
    ckpt = tmp_path / "ck"
    shutil.copytree(toy_checkpoint, ckpt)
    _truncate(ckpt / "model.safetensors")
    assert _eval(ckpt, tmp_path / "eval") == 2
    err = capsys.readouterr().err
    assert "model.safetensors: unreadable safetensors file" in err and "Traceback" not in err


def test_eval_of_a_wrong_shape_checkpoint_is_a_clean_error(tmp_path, capsys):
    """The real tiny GS-FG^2, evaluated with another descriptor width than it was trained with."""
    from geosem.cli import main

    run = tmp_path / "run"
    assert main(["train", "--config", str(ROOT / "configs" / "tiny.yaml"), "--run-dir", str(run),
                 "train.max_steps=1", "train.val_every=-1"]) == 0
    assert _eval(run / "checkpoints" / "step_00000001", tmp_path / "eval", "model.descriptor_dim=8") == 2
    err = capsys.readouterr().err
    assert "weights have another shape than the model's" in err and "Traceback" not in err


def test_target_cache_files_get_the_umask_mode(tmp_path):
    import numpy as np

    from geosem.data import targets as T

    old = os.umask(0o022)
    try:
        prov = T.Provenance(producer="synthetic-exact", producer_version="1", input_size=[8, 16])
        depth = {"depth_m": np.ones((8, 16), np.float32), "valid": np.ones((8, 16), np.uint8),
                 "scale": np.ones(1, np.float32)}
        path = T.write_target(tmp_path, "grd_depth", "NewYork/panorama/a.jpg", depth, prov)
    finally:
        os.umask(old)
    assert oct(os.stat(path).st_mode & 0o777) == oct(0o644)
