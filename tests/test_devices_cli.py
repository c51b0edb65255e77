"""``geosem env`` and a fresh-process import of ``devices``, with and without a broken torch-npu.

The fake torch-npu is a package whose import raises like an install without CANN, plus a
``dist-info`` that registers it as a ``torch.backends`` entry point, so a plain ``import torch``
with backend autoload on fails exactly as on a real broken host.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

BROKEN_MSG = "libhccl.so: cannot open shared object file"
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def fake_npu_dir(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("fake_npu")
    (root / "torch_npu").mkdir()
    (root / "torch_npu" / "__init__.py").write_text(f"raise ImportError({BROKEN_MSG!r})\n")
    info = root / "torch_npu-2.13.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: torch-npu\nVersion: 2.13.0\n")
    (info / "entry_points.txt").write_text("[torch.backends]\ntorch_npu = torch_npu:_autoload\n")
    return root


def _run(args: list[str], pythonpath: Path | None = None, **env_overrides: str | None):
    env = dict(os.environ)
    env.pop("TORCH_DEVICE_BACKEND_AUTOLOAD", None)  # the code under test must set it itself
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(pythonpath or ""), str(ROOT)) if p)
    for key, value in env_overrides.items():
        if value is None:
            env.pop(key, None)
        else:
            env[key] = value
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, env=env, cwd=ROOT,
                          timeout=120)


def test_cli_import_does_not_import_torch():
    code = "import sys, geosem.cli as c; c.build_parser(); print('torch' in sys.modules)"
    out = _run(["-c", code])
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


def test_geosem_env_runs():
    out = _run(["-m", "geosem", "env"])
    assert out.returncode == 0, out.stderr
    for needle in ("python: ", "torch: 2.", "torch-npu: ", "CANN: ", "accelerate: ", "deepspeed: ",
                   "transformers: ", "cuda devices: ", "npu devices: ", "resolved device (auto): ",
                   "bf16 supported: ", "distributed backend: ", "TORCH_DEVICE_BACKEND_AUTOLOAD: 0"):
        assert needle in out.stdout, f"{needle!r} missing from:\n{out.stdout}"


def test_geosem_env_with_broken_torch_npu(fake_npu_dir):
    out = _run(["-m", "geosem", "env"], pythonpath=fake_npu_dir)
    assert out.returncode == 0, out.stderr
    assert f"ImportError: {BROKEN_MSG}" in out.stdout
    assert "torch-npu: 2.13.0, unavailable: torch-npu 2.13.0 is installed but failed to import" in out.stdout
    assert "skipped npu: " in out.stdout and "torch_npu = torch_npu:_autoload" in out.stdout


def test_geosem_env_json_with_broken_torch_npu(fake_npu_dir):
    out = _run(["-m", "geosem", "env", "--json", "--device", "npu"], pythonpath=fake_npu_dir)
    assert out.returncode == 1  # an explicitly requested device that cannot be used
    report = json.loads(out.stdout)
    assert report["npu"]["installed"] and report["npu"]["error"] == f"ImportError: {BROKEN_MSG}"
    assert BROKEN_MSG in report["resolved"]["error"] and report["resolved"]["device"] is None
    assert report["env"]["TORCH_DEVICE_BACKEND_AUTOLOAD"] == "0"


def test_fake_breaks_plain_torch_with_autoload_on(fake_npu_dir):
    """Control: the fake really breaks ``import torch`` when autoload is on; env reports it."""
    out = _run(["-m", "geosem", "env"], pythonpath=fake_npu_dir, TORCH_DEVICE_BACKEND_AUTOLOAD="1")
    assert out.returncode == 1
    assert "FAILED TO IMPORT" in out.stdout and "TORCH_DEVICE_BACKEND_AUTOLOAD=0" in out.stdout


def test_importing_devices_first_keeps_torch_usable(fake_npu_dir):
    code = (
        "import devices, torch\n"
        "from devices import resolve_device, DeviceUnavailable\n"
        "dev = resolve_device('auto')\n"
        "try:\n    resolve_device('npu')\nexcept DeviceUnavailable as e:\n    err = str(e)\n"
        "import json; print(json.dumps({'type': dev.type, 'reasons': list(dev.reasons), 'err': err,\n"
        "    'x': (torch.ones(2) * 2).tolist()}))\n"
    )
    out = _run(["-c", code], pythonpath=fake_npu_dir)
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert result["x"] == [2.0, 2.0]
    assert BROKEN_MSG in result["reasons"][0] and BROKEN_MSG in result["err"]
