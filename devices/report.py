"""The environment report behind ``geosem env``: what a bug report needs, as a JSON-able dict.

The torch-free part (python, package versions from metadata, CANN, environment variables,
autoload entry points) is collected first, so the report still prints when torch itself
fails to import.
"""

from __future__ import annotations

import importlib.metadata
import os
import platform
import sys
from typing import Any

PACKAGES = ("torch", "torch-npu", "accelerate", "deepspeed", "transformers", "numpy", "safetensors")
ENV_VARS = (
    "TORCH_DEVICE_BACKEND_AUTOLOAD", "TORCH_NPU_FALLBACK_CPU_DISABLE", "ASCEND_RT_VISIBLE_DEVICES",
    "CUDA_VISIBLE_DEVICES", "ASCEND_TOOLKIT_HOME", "ASCEND_HOME_PATH", "HCCL_DETERMINISTIC",
    "HCCL_CONNECT_TIMEOUT", "HCCL_EXEC_TIMEOUT", "HCCL_IF_IP", "HCCL_SOCKET_IFNAME",
    "CUBLAS_WORKSPACE_CONFIG", "RANK", "LOCAL_RANK", "WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT",
    "ACCELERATE_USE_CPU", "DS_ACCELERATOR",
)


def _version(dist: str) -> str | None:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


def _autoload_entry_points() -> list[str]:
    """Extensions torch would import at ``import torch`` when autoload is on."""
    return sorted(f"{ep.name} = {ep.value}" for ep in importlib.metadata.entry_points(group="torch.backends"))


def collect_static() -> dict[str, Any]:
    from devices.npu import find_cann

    cann = find_cann()
    return {
        "python": sys.version.split()[0],
        "executable": sys.executable,
        "platform": platform.platform(),
        "packages": {name: _version(name) for name in PACKAGES},
        "cann": {"home": cann.home, "source": cann.source, "version": cann.version,
                 "searched": list(cann.searched)},
        "env": {name: os.environ.get(name) for name in ENV_VARS},
        "torch_backend_entry_points": _autoload_entry_points(),
    }


def _cuda_info(torch: Any) -> dict[str, Any]:
    available = torch.cuda.is_available()
    count = torch.cuda.device_count() if available else 0
    return {"torch_cuda": torch.version.cuda, "available": available, "count": count,
            "names": [torch.cuda.get_device_name(i) for i in range(count)]}


def _npu_info() -> dict[str, Any]:
    from devices.npu import probe_npu

    probe = probe_npu()
    return {"installed": probe.installed, "version": probe.version, "importable": probe.module is not None,
            "count": probe.count, "reason": probe.reason, "error": probe.error, "notes": list(probe.notes)}


def _resolved_info(spec: str) -> dict[str, Any]:
    from devices import DeviceUnavailable, bf16_supported, dist_backend, dist_env, resolve_device

    out: dict[str, Any] = {"requested": spec}
    try:
        dev = resolve_device(spec)
    except (DeviceUnavailable, ValueError) as err:
        out.update(device=None, error=str(err))
        return out
    env = dist_env()
    out.update(device=str(dev.device), skipped=list(dev.reasons), bf16_supported=bf16_supported(dev),
               backend=dist_backend(dev), rank=env.rank, local_rank=env.local_rank,
               world_size=env.world_size, local_world_size=env.local_world_size)
    return out


def collect_report(device: str = "auto", deterministic: bool = False) -> dict[str, Any]:
    """The full report; ``report['resolved']['error']`` is set when ``device`` is unusable.
    ``deterministic``: apply ``devices.set_deterministic(True)`` (``run.deterministic=true``)
    first, so ``report['deterministic']`` shows what a deterministic run sets."""
    report = collect_static()
    try:
        import torch
    except Exception as err:  # a broken autoloaded backend, for instance
        report["torch_import_error"] = f"{type(err).__name__}: {err}"
        return report
    report["torch"] = torch.__version__
    report["cuda"] = _cuda_info(torch)
    report["npu"] = _npu_info()
    from devices.dist import deterministic_state, set_deterministic

    if deterministic:
        set_deterministic(True)
    report["deterministic"] = {"applied": deterministic, **deterministic_state()}
    report["resolved"] = _resolved_info(device)
    from devices.fingerprint import machine_fingerprint

    report["fingerprint"] = machine_fingerprint(report["resolved"].get("device"))
    return report
