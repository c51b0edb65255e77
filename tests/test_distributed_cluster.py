"""Cluster behaviour on gloo CPU processes: rank 0 decides and the others follow (checkpoint
choice, errors), the shared-file-system check, the resumed step every rank asserts, and the
per-rank logging (one warning per event)."""

import json
import subprocess
from pathlib import Path

import pytest
from dist_helpers import ENV, torchrun, train

HERE = Path(__file__).resolve().parent
TOY = ["data.dataset=toy", "model.backend=toy", "run.device=cpu", "train.val_images=0", "train.val_every=-1",
       "train.image_every=0", "train.log_every=1", "train.global_batch=6", "run.deterministic=true"]


@pytest.mark.slow
def test_rank_agreement_helpers(tmp_path):
    res = subprocess.run(torchrun(2, str(HERE / "_ranks_main.py"), str(tmp_path)), env=ENV,
                         capture_output=True, text=True, timeout=180)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    seen = [json.loads((tmp_path / f"rank{r}.json").read_text()) for r in range(2)]
    for s in seen:
        assert s["on_main"] == "chosen by rank 0"
        assert s["on_main_error"] == "ValueError: rank 0 says no"  # raised on every rank, none left waiting
        assert s["shared_ok"] == "" and s["same"] == ""
        assert s["not_shared"].startswith("NotSharedError: run dir") and "rank 1 on" in s["not_shared"]
        assert "rank 0" not in s["not_shared"].split("cannot read")[0]
        assert s["differ"] == "RuntimeError: the processes disagree on the step: rank 0: 7, rank 1: 8"
        assert s["max"] == [1.0, 0.0]
        assert s["leftovers"] == []  # the nonce file is removed


@pytest.mark.slow
def test_resume_is_chosen_by_rank_0(tmp_path):
    run = tmp_path / "run"
    train(run, "tiny", *TOY, "train.max_steps=4", "--stop-at-step", "2", processes=2)
    (run / "checkpoints" / "step_00000003").mkdir()  # a damaged newer checkpoint: skipped, set aside once
    train(run, "tiny", *TOY, "train.max_steps=4", "--resume", "auto", processes=2)
    log = (run / "train.log").read_text()
    assert log.count("resumed ") == 1 and "at step 2" in log and "step 4/4" in log
    assert log.count("skipped a damaged checkpoint") == 1
    assert len(list((run / "checkpoints").glob(".step_00000003.damaged-*"))) == 1
    for r in (1,):  # every rank resumed the checkpoint rank 0 chose, at its step
        rank_log = (run / "logs" / f"train_rank{r}.log").read_text()
        assert f" [{r}/" in rank_log and "resumed " in rank_log and "at step 2" in rank_log
    assert not list(run.glob(".write_probe-*")) and not list(run.glob(".shared_fs-*"))


@pytest.mark.slow
def test_one_warning_per_event_on_stderr(tmp_path):
    """A bad step every rank agrees on is warned once on stderr (rank 0), and each rank's own log has it."""
    run = tmp_path / "run"
    cmd = torchrun(2, str(HERE / "_nan_step_main.py"), str(run))
    res = subprocess.run(cmd, env=ENV, capture_output=True, text=True, timeout=180)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    skipped = [ln for ln in res.stderr.splitlines() if "step 2 skipped: non-finite" in ln]
    assert len(skipped) == 1 and " [0/" in skipped[0], res.stderr[-3000:]
    assert "step 2 skipped" in (run / "logs" / "train_rank1.log").read_text()
    assert (run / "logs" / "faults_rank1.log").exists() and (run / "faults.log").exists()
