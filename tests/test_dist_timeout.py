"""A hung peer ends every rank with a clear message (issue 27, item 8): ``run.dist_timeout_s``
is the process group's timeout. Two CPU processes (gloo, torchrun); rank 1 stops itself
(SIGSTOP) at step 2 and rank 0's all-reduce times out after 30 s instead of gloo's 30 minutes;
torchrun then ends rank 1 (SIGTERM, SIGKILL after its grace period)."""

from __future__ import annotations

import socket
import subprocess
import sys

import pytest
from fault_helpers import ENV, ROOT, TOY, Timed

pytestmark = pytest.mark.slow

STOP_RANK_1 = """
import os, signal, sys
import geosem.train.loop as loop
_step = loop.Trainer._step
def _step_or_hang(self, it):
    if os.environ.get("RANK") == "1" and self.state.global_step == 2:
        os.kill(os.getpid(), signal.SIGSTOP)  # a hung peer: alive, never answering
    return _step(self, it)
loop.Trainer._step = _step_or_hang
from geosem.cli import main
sys.argv = ["geosem"] + sys.argv[1:]
sys.exit(main())
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_stopped_peer_ends_every_rank_with_a_clear_message(tmp_path):
    launcher = tmp_path / "launch.py"
    launcher.write_text(STOP_RANK_1)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr",
           "127.0.0.1", "--master_port", str(_free_port()), str(launcher), "train", "--config",
           str(ROOT / "configs" / "tiny.yaml"), "--run-dir", str(tmp_path / "run"), *TOY,
           "train.global_batch=4", "train.max_steps=6", "train.val_every=-1", "data.num_workers=0",
           "run.dist_timeout_s=30"]  # more than the ranks' start-up skew on a loaded 2-core machine
    run = Timed(cmd, env={**ENV, "ACCELERATE_USE_CPU": "1"})
    code = run.wait(300)
    assert code not in (None, 0), run.text[-4000:]
    message = "rank 0: a collective operation waited longer than run.dist_timeout_s"
    assert message in run.text, run.text[-4000:]
    assert run.seconds_after("waited longer than run.dist_timeout_s") < 60  # torchrun's grace, then SIGKILL
    left = subprocess.run(["pgrep", "-f", str(launcher)], capture_output=True, text=True).stdout.split()
    assert not left  # no rank left behind
