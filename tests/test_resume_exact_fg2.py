"""Exact resume with the real (tiny) GS-FG^2: mid-epoch ``--stop-at-step``, a real SIGTERM, and
SIGKILLs at random moments followed by ``--resume auto``, all bit-identical to one uninterrupted run.

10 training samples / global batch 2 = 5 steps per epoch: every interruption below falls inside
an epoch; one loader worker; validation (which picks ``best``) and image logging on.
"""

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from resume_helpers import assert_same_state, final_state

from geosem.config import load_config

ROOT = Path(__file__).resolve().parents[1]
STEPS = 9
OVERRIDES = ["run.deterministic=true", "train.global_batch=2", f"train.max_steps={STEPS}",
             "data.num_workers=1", "train.val_every=4", "train.image_every=3", "train.ckpt_every=0",
             "train.keep_last=2"]


def _cfg(*extra):
    return load_config(ROOT / "configs" / "tiny.yaml", OVERRIDES + list(extra))


def _train(run_dir, resume=None, stop_at_step=0, *extra):
    from geosem.train.cli_train import train_main

    return train_main(_cfg(*extra), Path(run_dir), resume, stop_at_step)


def _final(run_dir) -> tuple[dict, dict]:
    return final_state(run_dir, STEPS)


def _assert_same(run_dir, reference):
    assert_same_state(run_dir, reference, STEPS)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """One uninterrupted run, in this process, on one thread (the subprocesses use one too)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    run = tmp_path_factory.mktemp("full")
    assert _train(run) == 0
    yield _final(run)
    torch.set_num_threads(before)


def test_stop_at_a_mid_epoch_step_then_resume_is_exact(tmp_path, reference):
    assert _train(tmp_path, None, 7) == 0  # step 7 = step 2 of epoch 1
    assert (tmp_path / "checkpoints" / "step_00000007").is_dir()
    assert _train(tmp_path, "auto") == 0
    _assert_same(tmp_path, reference)


def test_sigterm_mid_epoch_then_resume_is_exact(tmp_path, reference, monkeypatch):
    from geosem.train.loop import Trainer

    step = Trainer._step

    def step_with_signal(self, it):
        if self.state.global_step == 2:  # SIGTERM arrives during step 3 (of 5 in epoch 0)
            os.kill(os.getpid(), signal.SIGTERM)
        return step(self, it)

    monkeypatch.setattr(Trainer, "_step", step_with_signal)
    assert _train(tmp_path) == 143
    assert [p.name for p in (tmp_path / "checkpoints").glob("step_*")] == ["step_00000003"]
    monkeypatch.setattr(Trainer, "_step", step)
    assert _train(tmp_path, "auto") == 0
    _assert_same(tmp_path, reference)


def _started(log: Path, before: int, proc, timeout: float = 60.0) -> bool:
    """Wait until ``log`` has more "run directory" lines (one per training start) than ``before``."""
    end = time.monotonic() + timeout
    while time.monotonic() < end and proc.poll() is None:
        if _starts(log) > before:
            return True
        time.sleep(0.02)
    return False


def _starts(log: Path) -> int:
    return log.read_text(errors="replace").count("INFO run directory") if log.is_file() else 0


@pytest.mark.slow  # up to 12 training subprocesses, 3 of them killed
def test_sigkill_at_random_moments_then_resume_auto_is_exact(tmp_path, reference):
    """3 SIGKILLs at random moments of the training (checkpoint saves, validation, image logging
    and loader prefetch included: a checkpoint every 2 steps), each followed by ``--resume auto``."""
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "geosem", "train", "--config", str(ROOT / "configs" / "tiny.yaml"),
           "--run-dir", str(tmp_path / "run"), "--resume", "auto", *OVERRIDES, "train.ckpt_every=2"]
    rng = random.Random(11)
    kills, log = 0, tmp_path / "run" / "train.log"
    for attempt in range(12):
        before = _starts(log)
        with open(tmp_path / f"out_{attempt}.txt", "w") as out:
            proc = subprocess.Popen(cmd, env=env, stdout=out, stderr=subprocess.STDOUT)
            if kills < 3 and _started(log, before, proc):
                time.sleep(rng.uniform(0.0, 1.5))
                if proc.poll() is None:
                    proc.send_signal(signal.SIGKILL)
                    kills += 1
            code = proc.wait(timeout=120)
        if code == 0:
            break
        assert code == -signal.SIGKILL, (tmp_path / f"out_{attempt}.txt").read_text()[-3000:]
    assert code == 0 and kills >= 2, f"{kills} kills"
    _assert_same(tmp_path / "run", reference)


def test_train_loader_never_moves_the_global_generator():
    """The cause of the mid-epoch drift: each ``iter(loader)`` drew its workers' base seed from
    torch's global generator, which the loss samples from; a resume makes one extra ``iter``."""
    from geosem.train import build
    from geosem.train.batching import resolve_batch
    from geosem.train.toy import ToyDataset

    cfg = _cfg("data.dataset=toy", "model.backend=toy")
    loader = build.train_loader(cfg, build.EpochSeeded(ToyDataset("train"), 0), resolve_batch(2, 0, 1), 0)
    before = torch.get_rng_state()
    build.seed_train_loader(loader, 0, 0, epoch=3)
    first = iter(loader)._base_seed
    assert torch.equal(before, torch.get_rng_state())
    build.seed_train_loader(loader, 0, 0, epoch=3)  # a resume inside epoch 3: the same worker seeds
    assert iter(loader)._base_seed == first
