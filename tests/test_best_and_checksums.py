"""``best/`` stays consistent with ``trainer.json`` after any kill (issue 27, item 2), and every
checkpoint file carries a SHA-256 that resume and eval verify (item 10). Toy doubles."""

from __future__ import annotations

import json
import os
import shutil
import signal

import pytest
from fault_helpers import ROOT, TOY, Timed, script

from geosem.train.checkpoint import (
    CheckpointError,
    CheckpointWriter,
    best_problem,
    find_resumable,
    load_checkpoint,
    repair_best,
)

TINY = str(ROOT / "configs" / "tiny.yaml")
RUN = [*TOY, "train.global_batch=40", "train.lr=0.01", "train.val_every=2", "train.ckpt_every=0",
       "train.keep_last=1", "train.val_max_samples=8"]

KILL_IN_BEST_COPY = """
import os, signal
import geosem.train.checkpoint as ck
_copy, _n = ck._copy_synced, [0]
def _copy_then_die(src, dst):
    _n[0] += 1
    if _n[0] == 3:  # inside the copy into best/: some files copied, others not
        os.kill(os.getpid(), signal.SIGKILL)
    _copy(src, dst)
ck._copy_synced = _copy_then_die
"""


def _cli(*argv) -> int:
    from geosem.cli import main

    return main(list(argv))


def _step(ckpt) -> int:
    return int(json.loads((ckpt / "trainer.json").read_text())["global_step"])


@pytest.fixture(scope="module")
def killed_in_copy(tmp_path_factory):
    """A run SIGKILLed inside its first copy into best/ (after step_2 was saved with best_step=2)."""
    run = tmp_path_factory.mktemp("killed") / "run"
    proc = Timed(script(KILL_IN_BEST_COPY, ["train", "--config", TINY, "--run-dir", str(run), *RUN,
                                            "train.max_steps=4"]))
    assert proc.wait(180) == -signal.SIGKILL, proc.text[-3000:]
    ck = run / "checkpoints"
    assert not (ck / "best").exists() and list(ck.glob(".best.tmp-*"))  # the kill hit the copy
    assert json.loads((ck / "step_00000002" / "trainer.json").read_text())["best_step"] == 2
    return run


def test_eval_after_a_kill_in_the_best_copy_evaluates_the_best_step(tmp_path, killed_in_copy):
    run = tmp_path / "run"
    shutil.copytree(killed_in_copy, run)
    assert _cli("eval", "--checkpoint", str(run), "--ransac", "off", "--split", "val") == 0
    assert (run / "eval" / "best-step_00000002_val" / "metrics.json").is_file()  # not the last step
    assert best_problem(run / "checkpoints", 2) is None  # re-copied, verified


def test_resume_after_a_kill_in_the_best_copy_restores_best(tmp_path, killed_in_copy):
    run = tmp_path / "run"
    shutil.copytree(killed_in_copy, run)
    assert _cli("train", "--config", TINY, "--run-dir", str(run), "--resume", "auto", *RUN,
                "train.max_steps=4") == 0
    log = (run / "train.log").read_text()
    assert "re-copied it from step_00000002" in log
    best_step = json.loads((run / "checkpoints" / "step_00000004" / "trainer.json").read_text())["best_step"]
    assert best_problem(run / "checkpoints", best_step) is None
    assert _step(run / "checkpoints" / "best") == best_step


def test_study_best_after_a_kill_in_the_copy_is_the_best_step_not_the_last(tmp_path, killed_in_copy):
    from geosem.analysis.study import checkpoint_of

    class _Run:
        key, dir = "v/s0", tmp_path / "run"

    shutil.copytree(killed_in_copy, _Run.dir)
    path, step = checkpoint_of(_Run, "best")
    assert path.name == "best" and step == 2


class _Main:
    is_main_process, process_index, num_processes = True, 0, 1

    def wait_for_everyone(self):
        pass


def _save(w: CheckpointWriter, step: int, best_step: int):
    import torch

    return w.save(step, {"w": torch.full((3,), float(step))}, {"state": {}, "param_groups": []},
                  {"global_step": step, "best_step": best_step}, "x: 1\n")


def test_rotation_keeps_the_best_step_until_best_holds_it(tmp_path):
    w = CheckpointWriter(tmp_path, _Main(), keep_last=1)
    _save(w, 1, 1)  # killed before mark_best: best/ never written
    _save(w, 2, 1)
    _save(w, 3, 1)
    names = sorted(p.name for p in (tmp_path / "checkpoints").iterdir())
    assert names == ["step_00000001", "step_00000003"]  # step_1 kept for best/
    assert "re-copied" in repair_best(tmp_path)
    _save(w, 4, 1)
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == ["best", "step_00000004"]


def test_a_best_of_another_step_or_damaged_is_recopied(tmp_path):
    w = CheckpointWriter(tmp_path, _Main(), keep_last=3)
    w.mark_best(_save(w, 1, 1))
    _save(w, 2, 2)  # best_step moved to 2; best/ still holds step 1 (a kill before mark_best)
    assert best_problem(tmp_path / "checkpoints", 2) == "holds step 1"
    assert "holds step 1; re-copied it from step_00000002" in repair_best(tmp_path)
    _flip(tmp_path / "checkpoints" / "best" / "model.safetensors")
    assert best_problem(tmp_path / "checkpoints", 2).startswith("is damaged (model.safetensors differs")
    repair_best(tmp_path)
    assert best_problem(tmp_path / "checkpoints", 2) is None
    assert list((tmp_path / "checkpoints").glob(".best.damaged-*"))  # set aside, kept for inspection


# ---- content checksums -----------------------------------------------------------------------------
def _flip(path, n: int = 16) -> None:
    """Flip ``n`` bytes at the end of the file (tensor data, not the header: it still loads)."""
    data = bytearray(path.read_bytes())
    for i in range(1, n + 1):
        data[-i] ^= 0xFF
    path.write_bytes(bytes(data))


@pytest.fixture(scope="module")
def three_steps(tmp_path_factory):
    run = tmp_path_factory.mktemp("sums") / "run"
    assert _cli("train", "--config", TINY, "--run-dir", str(run), *TOY, "train.global_batch=40",
                "train.val_every=-1", "train.max_steps=3", "train.ckpt_every=1", "train.keep_last=3") == 0
    return run


def test_every_checkpoint_file_has_its_sha256(three_steps):
    ck = three_steps / "checkpoints" / "step_00000003"
    sums = json.loads((ck / "checksums.json").read_text())["sha256"]
    assert set(sums) == {p.name for p in ck.iterdir()} - {"checksums.json"}


def test_flipped_bytes_are_damage_resume_falls_back_and_sets_it_aside(tmp_path, three_steps, capsys):
    run = tmp_path / "run"
    shutil.copytree(three_steps, run)
    latest = run / "checkpoints" / "step_00000003"
    _flip(latest / "model.safetensors")
    with pytest.raises(CheckpointError, match="model.safetensors differs from its recorded SHA-256"):
        load_checkpoint(latest)
    assert find_resumable(run)[0].name == "step_00000002"
    assert _cli("eval", "--checkpoint", str(latest), "--ransac", "off", "--split", "val") == 2
    assert "damaged checkpoint (content checksum)" in capsys.readouterr().err
    assert _cli("train", "--config", TINY, "--run-dir", str(run), "--resume", str(latest), *TOY,
                "train.global_batch=40", "train.val_every=-1", "train.max_steps=3", "train.ckpt_every=1",
                "train.keep_last=3") == 2
    assert _cli("train", "--config", TINY, "--run-dir", str(run), "--resume", "auto", *TOY,
                "train.global_batch=40", "train.val_every=-1", "train.max_steps=3", "train.ckpt_every=1",
                "train.keep_last=3") == 0
    assert list((run / "checkpoints").glob(".step_00000003.damaged-*"))
    assert load_checkpoint(run / "checkpoints" / "step_00000003")["trainer"]["global_step"] == 3  # redone
    assert "skipped a damaged checkpoint" in (run / "train.log").read_text()


def test_an_edited_optimizer_json_is_damage(tmp_path, three_steps):
    run = tmp_path / "run"
    shutil.copytree(three_steps, run)
    f = run / "checkpoints" / "step_00000003" / "optimizer.json"
    f.write_text(f.read_text().replace('"lr": 0.0', '"lr": 0.5', 1) + " ")
    with pytest.raises(CheckpointError, match="optimizer.json differs"):
        load_checkpoint(f.parent)
    assert os.path.isdir(run / "checkpoints" / "step_00000002")
