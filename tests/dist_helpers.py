"""Helpers of the multi-process tests: `geosem train` on N gloo CPU processes under torchrun."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import torch
from safetensors.torch import load_file

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "ACCELERATE_USE_CPU": "1",
       "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def torchrun(processes: int, *argv: str) -> list[str]:
    """The command line of ``python <argv>`` (``-m ...`` or a script) on ``processes`` local ranks."""
    if processes == 1:
        return [sys.executable, *argv]
    return [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", str(processes),
            "--master_addr", "127.0.0.1", "--master_port", str(free_port()), *argv]


def train(run_dir: Path, config: str, *args: str, processes: int = 1, timeout: int = 300,
          env: dict | None = None) -> Path:
    """``geosem train --config <config> --run-dir <run_dir> <args>``; asserts it succeeded."""
    cmd = torchrun(processes, "-m", "geosem", "train", "--config", config, "--run-dir", str(run_dir), *args)
    # the test's working directory (a tmp folder, tests/conftest.py): relative paths stay under it
    res = subprocess.run(cmd, env={**ENV, **(env or {})}, capture_output=True, text=True, timeout=timeout)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    return run_dir


def final_weights(run_dir: Path, step: int) -> dict[str, torch.Tensor]:
    return load_file(str(run_dir / "checkpoints" / f"step_{step:08d}" / "model.safetensors"))
