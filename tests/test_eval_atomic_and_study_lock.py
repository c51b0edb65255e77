"""``geosem eval`` writes its folder atomically and an incomplete folder is never read as
complete (issue 27, item 6); the study locks each run's evaluation and diagnosis (item 7)."""

from __future__ import annotations

import json
import multiprocessing as mp
import shutil
import signal

import pytest
from fault_helpers import ROOT, TOY, Timed, script

TINY = str(ROOT / "configs" / "tiny.yaml")

KILL_AFTER_FIRST_MODE = """
import os, signal
import geosem.train.evaluate as ev
_write, _n = ev.write_predictions, [0]
def _write_then_die(path, rows):
    _write(path, rows)
    _n[0] += 1
    if _n[0] == 1:  # one mode's predictions written, the other mode and metrics.json not
        os.kill(os.getpid(), signal.SIGKILL)
ev.write_predictions = _write_then_die
"""


@pytest.fixture(scope="module")
def toy_run(tmp_path_factory):
    from geosem.cli import main

    run = tmp_path_factory.mktemp("evalrun") / "run"
    assert main(["train", "--config", TINY, "--run-dir", str(run), *TOY, "train.global_batch=40",
                 "train.max_steps=2", "train.val_every=-1"]) == 0
    return run


def _eval_argv(run, out, *extra):
    return ["eval", "--checkpoint", str(run), "--split", "val", "--ransac", "both", "--out", str(out), *extra]


def test_a_kill_inside_the_eval_writes_leaves_the_previous_folder_whole(tmp_path, toy_run):
    from geosem.analysis.compare import folder_metrics
    from geosem.cli import main

    out = tmp_path / "eval"
    assert main(_eval_argv(toy_run, out, "eval.max_samples=12")) == 0  # a complete older evaluation
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    proc = Timed(script(KILL_AFTER_FIRST_MODE, _eval_argv(toy_run, out, "eval.max_samples=6")))
    assert proc.wait(180) == -signal.SIGKILL, proc.text[-2000:]
    after = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert after == before  # never a new no_ransac/ beside an old ransac/ and an old metrics.json
    assert list(tmp_path.glob(".eval.tmp-*"))  # the killed evaluation's files stayed out of sight
    assert len(folder_metrics(out)["ransac/loc_m"].ids) == 12
    assert main(_eval_argv(toy_run, out, "eval.max_samples=6")) == 0  # a rerun replaces it whole
    assert len(folder_metrics(out)["no_ransac/loc_m"].ids) == 6
    assert not list(tmp_path.glob(".eval.*"))  # and removes the killed evaluation's leftover


def _dead_pid() -> int:
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def _folder(path, text):
    path.mkdir(parents=True)
    (path / "metrics.json").write_text(text)
    return path


def test_atomic_dir_removes_only_the_leftovers_of_writers_killed_on_this_host(tmp_path):
    """A killed writer's temporary folder goes; a living writer's, another host's, and other
    folders' stay."""
    import os
    import socket

    from geosem.train.serialize import atomic_dir

    host, out = socket.gethostname(), tmp_path / "eval"
    _folder(out, "old")
    dead = _folder(tmp_path / f".eval.tmp-{host}-{_dead_pid()}", "half")
    dead_old = _folder(tmp_path / f".eval.old-{host}-{_dead_pid()}", "older")  # final exists: removed
    alive = _folder(tmp_path / f".eval.tmp-{host}-{os.getppid()}", "writing")
    remote = _folder(tmp_path / f".eval.tmp-otherhost-{_dead_pid()}", "writing elsewhere")
    other = _folder(tmp_path / f".eval_1.tmp-{host}-{_dead_pid()}", "another folder's")
    with atomic_dir(out) as dest:
        (dest / "metrics.json").write_text("new")
    assert (out / "metrics.json").read_text() == "new"
    assert not dead.exists() and not dead_old.exists()
    assert alive.is_dir() and remote.is_dir() and other.is_dir()


def test_atomic_dir_puts_back_a_folder_moved_aside_by_a_writer_killed_between_its_renames(tmp_path):
    """Killed between moving the old folder aside and renaming its own into place, a writer left
    no folder under the final name: the next writer puts the old one back before it starts, so
    that its own failure leaves the old folder, as after any other failure."""
    import socket

    from geosem.train.serialize import atomic_dir

    host, out = socket.gethostname(), tmp_path / "eval"
    pid = _dead_pid()
    _folder(tmp_path / f".eval.old-{host}-{pid}", "old, complete")
    _folder(tmp_path / f".eval.tmp-{host}-{pid}", "new, complete")
    with pytest.raises(RuntimeError, match="failed"), atomic_dir(out) as dest:
        (dest / "metrics.json").write_text("never")
        raise RuntimeError("the rerun failed")
    assert (out / "metrics.json").read_text() == "old, complete"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["eval"]


def test_compare_refuses_an_evaluation_folder_without_metrics_json(tmp_path, toy_run):
    """An incomplete folder (one written in place by an older version and killed) is refused."""
    from geosem.analysis.compare import folder_metrics
    from geosem.cli import main

    out = tmp_path / "eval"
    assert main(_eval_argv(toy_run, out)) == 0
    (out / "metrics.json").unlink()
    with pytest.raises(FileNotFoundError, match="incomplete evaluation folder .*interrupted"):
        folder_metrics(out)
    shutil.copytree(out, tmp_path / "other")
    assert main(["compare", str(out), str(tmp_path / "other"), "--out", str(tmp_path / "cmp")]) == 2


# ---- study: evaluation and diagnosis locked like training -------------------------------------------
def _hold(run_dir, doing, locked, done):
    from geosem.train.runlock import RunLock

    with RunLock(run_dir, doing=doing):
        locked.set()
        done.wait(60)


def test_the_study_skips_a_run_another_process_evaluates_and_says_so(tmp_path, monkeypatch, capsys):
    import geosem.analysis.study as st
    from geosem.analysis.study_config import load_study

    study = load_study("study_smoke", ["max_steps=2", "seeds=[0]"])
    run = st.plan_runs(study, tmp_path)[0]
    st.RunState(run, st.definition(study, run)).mark("train", 1.0)  # trained already
    evaluated = []
    monkeypatch.setattr(st, "_evaluate", lambda *a: evaluated.append(a))
    monkeypatch.setattr(st, "_diagnose", lambda *a: evaluated.append(a))
    monkeypatch.setattr("geosem.analysis.study_report.write_report", lambda *a, **k: {})
    ctx = mp.get_context("fork")
    locked, done = ctx.Event(), ctx.Event()
    other = ctx.Process(target=_hold, args=(run.dir, "evaluating / diagnosing (geosem study)", locked, done))
    other.start()
    try:
        assert locked.wait(30)
        st.run_study(study, tmp_path, progress=False, only=[run.variant.name])
    finally:
        done.set()
        other.join(30)
    err = capsys.readouterr().err
    assert f"skipping {run.key}" in err and f"pid {other.pid}" in err and "evaluating / diagnosing" in err
    assert not evaluated  # nothing evaluated twice, concurrently, into the same folders
    st.run_study(study, tmp_path, progress=False, only=[run.variant.name])  # the lock is free again
    assert len(evaluated) == len(study.eval.checkpoints) + (
        len(study.diagnose.checkpoints) if study.diagnose.enabled else 0)


def test_the_lock_record_names_what_its_holder_does(tmp_path):
    from geosem.train.runlock import RunDirLocked, RunLock

    ctx = mp.get_context("fork")
    locked, done = ctx.Event(), ctx.Event()
    other = ctx.Process(target=_hold, args=(tmp_path, "training (geosem train)", locked, done))
    other.start()
    try:
        assert locked.wait(30)
        with pytest.raises(RunDirLocked, match=r"in use by pid \d+ on host .*training \(geosem train\)"):
            RunLock(tmp_path).acquire()
    finally:
        done.set()
        other.join(30)
    assert json.loads((tmp_path / ".lock").read_text() or "{}") == {}
