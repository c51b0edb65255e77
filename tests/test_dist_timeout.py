"""A hung peer ends every rank with a clear message (issue 27, item 8): ``run.dist_timeout_s``
is the process group's timeout. Two CPU processes (gloo, torchrun); rank 1 stops itself
(SIGSTOP) at step 2 and rank 0's all-reduce times out after 30 s instead of gloo's 30 minutes;
torchrun then ends rank 1 (SIGTERM, SIGKILL after its grace period)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time

import pytest
from fault_helpers import ENV, ROOT, TOY, Timed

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


def _rank(rank: int, port: int, out) -> None:
    """One rank of a 2-process gloo group made by ``build.init_process_state`` (3 s timeout)."""
    import os
    import signal

    import torch
    from accelerate import PartialState

    from devices import bind_device
    from geosem.config import load_config
    from geosem.train import build
    from geosem.train.cli_train import is_dist_timeout

    os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE="2", LOCAL_WORLD_SIZE="2",
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), ACCELERATE_USE_CPU="1")
    PartialState._reset_state()  # a forked test process: forget the parent's single-process state
    cfg = load_config("tiny", ["run.dist_timeout_s=3"])
    build.init_process_state(cfg, bind_device("cpu"))
    torch.distributed.barrier()
    if rank == 1:
        os.kill(os.getpid(), signal.SIGSTOP)  # hangs here; its parent kills it
    t0 = time.monotonic()
    try:
        torch.distributed.all_reduce(torch.ones(1))
        out.put(("no error", 0.0))
    except RuntimeError as e:
        out.put((f"timeout={is_dist_timeout(e)}", time.monotonic() - t0))
    out.close()
    out.join_thread()  # the queue's feeder thread must deliver before os._exit
    os._exit(0)


def test_the_process_group_gets_run_dist_timeout_s():
    import multiprocessing as mp
    import signal

    import accelerate  # noqa: F401 (imported once here, not in each forked rank: minutes under load)
    import torch  # noqa: F401

    import geosem.train.cli_train  # noqa: F401

    ctx = mp.get_context("fork")
    out, port = ctx.Queue(), _free_port()
    procs = [ctx.Process(target=_rank, args=(r, port, out)) for r in (0, 1)]
    for p in procs:
        p.start()
    try:
        what, waited = out.get(timeout=240)
    finally:
        for p in procs:
            if p.is_alive():
                os.kill(p.pid, signal.SIGKILL)
            p.join(10)
    assert what == "timeout=True" and 2.5 < waited < 30  # 3 s, not gloo's 30 minutes


def test_the_default_timeout_is_minutes_on_cpu():
    from devices import bind_device
    from geosem.config import load_config
    from geosem.train.build import dist_timeout_s

    assert dist_timeout_s(load_config("tiny"), bind_device("cpu")) == 300.0
    assert dist_timeout_s(load_config("tiny", ["run.dist_timeout_s=42"]), bind_device("cpu")) == 42.0


@pytest.mark.slow
def test_a_stopped_peer_ends_every_rank_with_a_clear_message(tmp_path):
    launcher = tmp_path / "launch.py"
    launcher.write_text(STOP_RANK_1)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr",
           "127.0.0.1", "--master_port", str(_free_port()), str(launcher), "train", "--config",
           str(ROOT / "configs" / "tiny.yaml"), "--run-dir", str(tmp_path / "run"), *TOY,
           "train.global_batch=4", "train.max_steps=6", "train.val_every=-1", "data.num_workers=0",
           "run.dist_timeout_s=30"]  # more than the ranks' start-up skew on a loaded 2-core machine
    run = Timed(cmd, env={**ENV, "ACCELERATE_USE_CPU": "1"})
    code = run.wait(900)  # minutes of start-up on a loaded 2-core machine
    assert code not in (None, 0), run.text[-4000:]
    message = "rank 0: a collective operation waited longer than run.dist_timeout_s"
    assert message in run.text, run.text[-4000:]
    # then torchrun ends rank 1 (SIGTERM, SIGKILL after its 30 s grace): minutes at most, not gloo's 30
    # (216 s measured on 2 cores at load average 19, most of it the launcher's own shutdown)
    assert run.seconds_after("waited longer than run.dist_timeout_s") < 600
    left = subprocess.run(["pgrep", "-f", str(launcher)], capture_output=True, text=True).stdout.split()
    assert not left  # no rank left behind
