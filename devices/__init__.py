"""Device layer: NPU / CUDA / CPU resolution, precision regions, distributed and RNG helpers.

Importing this package sets ``TORCH_DEVICE_BACKEND_AUTOLOAD=0`` (unless the user set it)
*before* anything imports torch: a torch-npu install without Ascend CANN would otherwise make
a plain ``import torch`` fail (``ImportError: libhccl.so``) through torch's backend autoload.
``torch_npu`` is then imported explicitly (``importlib``) only when an NPU is asked for or
probed. ``torch_npu.contrib.transfer_to_npu`` is never used.

The package itself imports no torch: the public names below are loaded lazily from their
submodules on first access (so ``geosem --help`` stays fast), e.g.::

    from devices import resolve_device, feature_region, fp32_region
    dev = resolve_device("auto")        # ResolvedDevice(device=device('cpu'), reasons=[...])
    with feature_region(dev):
        feats = encoder(images)          # BF16 autocast
    with fp32_region(feats) as feats:    # autocast off, floating inputs upcast to float32
        loss = criterion(feats)
"""

from __future__ import annotations

import importlib
import os

os.environ.setdefault("TORCH_DEVICE_BACKEND_AUTOLOAD", "0")

# public name -> submodule that defines it
_EXPORTS = {
    "DeviceUnavailable": "devices.resolve",
    "ResolvedDevice": "devices.resolve",
    "resolve_device": "devices.resolve",
    "parse_device_spec": "devices.resolve",
    "as_device_type": "devices.resolve",
    "bind_device": "devices.bind",
    "describe_choice": "devices.bind",
    "check_bound_device": "devices.bind",
    "accelerate_cpu_flag": "devices.bind",
    "NpuProbe": "devices.npu",
    "probe_npu": "devices.npu",
    "find_cann": "devices.npu",
    "clear_npu_cache": "devices.npu",
    "BF16Unsupported": "devices.precision",
    "bf16_supported": "devices.precision",
    "feature_region": "devices.precision",
    "fp32_region": "devices.precision",
    "fp32": "devices.precision",
    "to_fp32": "devices.precision",
    "DistEnv": "devices.dist",
    "dist_env": "devices.dist",
    "dist_backend": "devices.resolve",
    "rank": "devices.dist",
    "local_rank": "devices.dist",
    "world_size": "devices.dist",
    "set_deterministic": "devices.dist",
    "deterministic_state": "devices.dist",
    "synchronize": "devices.runtime",
    "memory_stats": "devices.runtime",
    "reset_peak_memory": "devices.runtime",
    "is_out_of_memory": "devices.runtime",
    "empty_cache": "devices.runtime",
    "seed_everything": "devices.rng",
    "rng_state": "devices.rng",
    "set_rng_state": "devices.rng",
    "split_rng_state": "devices.rng",
    "join_rng_state": "devices.rng",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'devices' has no attribute '{name}'")
    value = getattr(importlib.import_module(_EXPORTS[name]), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
