"""Two CPU processes (gloo, torchrun) give the parameters of one process at the same global batch."""

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from _dist_train_main import ARGS, Recording
from _train_toy import make_trainer, params
from safetensors.torch import load_file

from geosem.train.fit import fit

HERE = Path(__file__).resolve().parent


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow  # torchrun: two training processes and a one-process reference
def test_two_processes_match_one(tmp_path):
    env = {**os.environ, "ACCELERATE_USE_CPU": "1", "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr",
           "127.0.0.1", "--master_port", str(_free_port()), str(HERE / "_dist_train_main.py"), str(tmp_path)]
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    two = load_file(str(tmp_path / "params.safetensors"))
    seen = [json.loads((tmp_path / f"seen_{r}.json").read_text()) for r in range(2)]

    model = Recording()
    one = make_trainer(tmp_path / "one", *ARGS, model=model)
    fit(one)
    for k, v in params(one).items():
        assert torch.allclose(v, two[k], atol=1e-5), k
    assert not set(seen[0]) & set(seen[1])
    assert len(seen[0]) == len(seen[1]) == 4 * 2  # 4 steps x 2 samples per process
    assert sorted(seen[0] + seen[1]) == sorted(model.seen)
    # validation ran on both shards of the val split (each sample once) and agrees
    vals = [json.loads((tmp_path / f"val_{r}.json").read_text()) for r in range(2)]
    assert abs(vals[0] - one.state.best_val) < 1e-4 and vals[0] == vals[1]
