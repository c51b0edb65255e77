"""Every exit path ends the process (issue 27, item 1).

A training error with DataLoader workers used to hang the process forever: the workers ignore
SIGTERM and multiprocessing joins its daemonic children at exit without a timeout. Each case
runs ``geosem train`` in a subprocess with a fault patched in and requires a non-zero exit
within 30 s of the error being printed (and the error printed)."""

from __future__ import annotations

import pytest
from fault_helpers import ROOT, TOY, Timed, copy_tiny_vigor, script

TINY = str(ROOT / "configs" / "tiny.yaml")
AFTER_ERROR_S = 30.0

RAISE_IN_DATASET = """
import geosem.train.toy as toy
def _fault(self, i):
    raise RuntimeError("injected fault in sample %d" % i)
toy.ToyDataset.__getitem__ = _fault
"""

DISK_FULL_AT_SAVE = """
import errno
import geosem.train.checkpoint as ck
def _full(*a, **k):
    raise OSError(errno.ENOSPC, "No space left on device")
ck.write_tensors = _full
"""


def _train(tmp_path, patch: str, *overrides: str, config: str = TINY, toy: bool = True) -> Timed:
    argv = ["train", "--config", config, "--run-dir", str(tmp_path / "run"), *(TOY if toy else []),
            "train.max_steps=4", "train.val_every=-1", *overrides]
    return Timed(script(patch, argv))


@pytest.mark.parametrize("workers", [0, 1, 2])
def test_an_exception_in_the_loader_ends_the_process(tmp_path, workers):
    run = _train(tmp_path, RAISE_IN_DATASET, f"data.num_workers={workers}")
    code = run.wait(180)
    assert code not in (None, 0), run.text[-3000:]
    assert "injected fault in sample" in run.text
    assert run.seconds_after("injected fault in sample") < AFTER_ERROR_S, run.text[-3000:]


def test_disk_full_at_a_checkpoint_ends_the_process(tmp_path):
    run = _train(tmp_path, DISK_FULL_AT_SAVE, "data.num_workers=2", "train.ckpt_every=2")
    code = run.wait(180)
    assert code == 2, run.text[-3000:]
    assert "geosem train: error: [Errno 28] No space left on device" in run.text
    assert run.seconds_after("No space left on device") < AFTER_ERROR_S


@pytest.mark.slow
def test_a_bad_image_with_the_default_worker_count_ends_the_process(tmp_path):
    """Real tiny GS-FG^2 on a private copy of the tiny set with one panorama cut short;
    ``data.num_workers=2`` is DataConfig's default (tiny.yaml sets 0)."""
    root = copy_tiny_vigor(tmp_path / "data")
    for pano in sorted(root.glob("*/panorama/*.jpg")):
        pano.write_bytes(pano.read_bytes()[:200])  # every panorama: the first batch meets one
    run = _train(tmp_path, "", f"data.root={root}", "data.num_workers=2", "train.global_batch=4",
                 toy=False)
    code = run.wait(240)
    assert code == 2, run.text[-3000:]
    assert "geosem train: error:" in run.text and ".jpg" in run.text
    assert run.seconds_after("geosem train: error:") < AFTER_ERROR_S


def test_the_exit_watchdog_ends_a_process_whose_exit_hangs(tmp_path):
    """A command that returns but whose interpreter exit blocks (here an atexit handler that
    sleeps for ten minutes) is ended by the watchdog, with the command's exit status."""
    import os

    hang = "import atexit, time\natexit.register(time.sleep, 600)"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "GEOSEM_EXIT_WATCHDOG_S": "2"}
    run = Timed(script(hang, ["synth", "--preset", "no_such_preset", "--out", str(tmp_path)]), env=env)
    assert run.wait(120) == 2, run.text[-2000:]
    assert "did not exit 2 s after its command ended (exit status 2); forcing the exit" in run.text
    assert run.seconds_after("forcing the exit") < 10


def test_shutdown_loader_iter_kills_workers_that_ignore_sigterm():
    import torch

    from geosem.exits import shutdown_loader_iter
    from geosem.train.build import worker_init

    class Slow(torch.utils.data.Dataset):
        def __len__(self):
            return 64

        def __getitem__(self, i):
            return torch.tensor(i)

    loader = torch.utils.data.DataLoader(Slow(), batch_size=2, num_workers=2, worker_init_fn=worker_init)
    it = iter(loader)
    next(it)
    workers = list(it._workers)
    assert all(w.is_alive() for w in workers)
    shutdown_loader_iter(it, timeout_s=5.0)
    assert not any(w.is_alive() for w in workers)
