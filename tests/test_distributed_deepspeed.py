"""DeepSpeed ZeRO-2 smoke test on the CPU, directly through deepspeed.initialize (DS_ACCELERATOR=cpu).

The config is ``launch/deepspeed_zero2.json``: ``torch_autocast`` bf16, not DeepSpeed's ``bf16``
mode, so the frozen encoder and the trainable weights stay float32.
"""

import importlib.util
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent


@pytest.mark.slow  # a DeepSpeed ZeRO-2 training in a subprocess
@pytest.mark.skipif(importlib.util.find_spec("deepspeed") is None,
                    reason="deepspeed is not installed (pip install --no-build-isolation deepspeed)")
def test_zero2_torch_autocast_keeps_fp32_weights(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {**os.environ, "DS_ACCELERATOR": "cpu", "RANK": "0", "LOCAL_RANK": "0", "WORLD_SIZE": "1",
           "LOCAL_WORLD_SIZE": "1", "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port),
           "OMP_NUM_THREADS": "1"}
    res = subprocess.run([sys.executable, str(HERE / "_deepspeed_smoke.py")], env=env, capture_output=True,
                         text=True, timeout=300, cwd=tmp_path)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert all(l == l and l < 1e6 for l in out["losses"]) and len(out["losses"]) == 3
    assert out["losses"][-1] != out["losses"][0]  # the optimizer stepped
    assert out["encoder_dtype"] == "torch.float32" and out["head_dtype"] == "torch.float32"
    assert out["encoder_unchanged"]
