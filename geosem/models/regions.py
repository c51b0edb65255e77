"""Precision regions for the model: the device layer's, or plain autocast where it is absent."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch

try:  # the device layer (package ``devices``) is the one home of precision rules
    from devices import feature_region as _feature_region
    from devices import fp32_region as _fp32_region
    from devices import to_fp32
except ImportError:  # pragma: no cover - only when the devices package is missing
    _feature_region = None
    _fp32_region = None

    def to_fp32(obj):
        """Floating tensors (also inside dicts, lists, tuples) cast to float32."""
        if isinstance(obj, torch.Tensor):
            return obj.float() if obj.is_floating_point() else obj
        if isinstance(obj, dict):
            return {k: to_fp32(v) for k, v in obj.items()}
        if isinstance(obj, (list, tuple)):
            return type(obj)(to_fp32(v) for v in obj)
        return obj


@contextlib.contextmanager
def feature_region(device: torch.device, enabled: bool = True) -> Iterator[None]:
    """BF16 autocast on ``device``'s type (the frozen encoder runs here); off when not enabled."""
    if not enabled:
        with fp32_region(device):
            yield
    elif _feature_region is not None:
        with _feature_region(device):
            yield
    else:
        with torch.autocast(device.type, dtype=torch.bfloat16):
            yield


@contextlib.contextmanager
def fp32_region(device: torch.device) -> Iterator[None]:
    """Autocast off on ``device``'s type (and wherever it is on): everything here is float32."""
    if _fp32_region is not None:
        with _fp32_region(device=device):
            yield
    else:
        with torch.autocast(device.type, enabled=False):
            yield
