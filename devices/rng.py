"""Seeding and pickle-free RNG state: python ``random``, numpy, torch CPU and device RNGs.

:func:`rng_state` returns a flat dict whose values are tensors or JSON-able plain values, so a
checkpoint can store it as safetensors + JSON (:func:`split_rng_state` /
:func:`join_rng_state`) without pickle. Keys::

    python.version  python.state [625] int64  python.gauss_next
    numpy.kind  numpy.keys [624] int64  numpy.pos  numpy.has_gauss  numpy.cached_gaussian
    torch.cpu [N] uint8    cuda.count  cuda.<i> [N] uint8    npu.count  npu.<i> [N] uint8
"""

from __future__ import annotations

import os
import random
import sys
import warnings
from typing import Any

import numpy as np
import torch

_MAX_SEED = 2**32 - 1


def _npu_module():
    """``torch.npu`` when torch-npu is already loaded and sees a device, else None (no probing)."""
    npu = getattr(torch, "npu", None) if "torch_npu" in sys.modules else None
    try:
        return npu if npu is not None and npu.is_available() else None
    except Exception:
        return None


def _device_modules() -> dict[str, Any]:
    out = {}
    if torch.cuda.is_available():
        out["cuda"] = torch.cuda
    npu = _npu_module()
    if npu is not None:
        out["npu"] = npu
    return out


def seed_everything(seed: int) -> int:
    """Seed python ``random``, numpy, torch and the CUDA / NPU RNGs; returns ``seed``."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed <= _MAX_SEED:
        raise ValueError(f"seed must be an integer in [0, {_MAX_SEED}], got {seed!r}")
    seed = int(seed)
    os.environ["PYTHONHASHSEED"] = str(seed)  # for worker processes started from here
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    for module in _device_modules().values():
        module.manual_seed_all(seed)
    return seed


def rng_state() -> dict[str, Any]:
    """Every RNG state as tensors and JSON-able values (see the module docstring)."""
    version, internal, gauss = random.getstate()
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    state: dict[str, Any] = {
        "python.version": int(version),
        "python.state": torch.tensor(internal, dtype=torch.int64),
        "python.gauss_next": gauss,
        "numpy.kind": str(kind),
        "numpy.keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)),
        "numpy.pos": int(pos),
        "numpy.has_gauss": int(has_gauss),
        "numpy.cached_gaussian": float(cached),
        "torch.cpu": torch.get_rng_state().clone(),
    }
    for name, module in _device_modules().items():
        states = module.get_rng_state_all()
        state[f"{name}.count"] = len(states)
        state.update({f"{name}.{i}": s.cpu().clone() for i, s in enumerate(states)})
    return state


_REQUIRED = ("python.version", "python.state", "python.gauss_next", "numpy.kind", "numpy.keys",
             "numpy.pos", "numpy.has_gauss", "numpy.cached_gaussian", "torch.cpu")


def _set_device_states(state: dict[str, Any], modules: dict[str, Any]) -> None:
    for name in ("cuda", "npu"):
        count = int(state.get(f"{name}.count", 0))
        if count == 0:
            continue
        module = modules.get(name)
        have = module.device_count() if module is not None else 0
        if have != count:
            warnings.warn(f"RNG state has {count} {name} device(s), this process sees {have}; "
                          f"restoring the first {min(count, have)}", RuntimeWarning, stacklevel=3)
        for i in range(min(count, have)):
            module.set_rng_state(state[f"{name}.{i}"].to(torch.uint8), i)


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore a dict from :func:`rng_state`; missing keys raise ValueError naming them."""
    missing = [k for k in _REQUIRED if k not in state]
    if missing:
        raise ValueError(f"RNG state lacks keys {missing}; expected the dict from devices.rng_state()")
    gauss = state["python.gauss_next"]
    internal = tuple(int(v) for v in state["python.state"].tolist())
    random.setstate((int(state["python.version"]), internal, None if gauss is None else float(gauss)))
    keys = state["numpy.keys"].numpy().astype(np.uint32)
    np.random.set_state((state["numpy.kind"], keys, int(state["numpy.pos"]),
                         int(state["numpy.has_gauss"]), float(state["numpy.cached_gaussian"])))
    torch.set_rng_state(state["torch.cpu"].to(torch.uint8).cpu())
    _set_device_states(state, _device_modules())


def split_rng_state(state: dict[str, Any]) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """``(tensors, meta)``: tensors for safetensors, the rest for JSON."""
    tensors = {k: v.contiguous() for k, v in state.items() if isinstance(v, torch.Tensor)}
    meta = {k: v for k, v in state.items() if not isinstance(v, torch.Tensor)}
    return tensors, meta


def join_rng_state(tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> dict[str, Any]:
    overlap = sorted(set(tensors) & set(meta))
    if overlap:
        raise ValueError(f"RNG state keys {overlap} appear both as tensors and as JSON values")
    return {**meta, **tensors}
