"""Precision regions for the model, from the device layer (the one home of precision rules)."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch

from devices import feature_region as _feature_region
from devices import fp32_region as _fp32_region
from devices import to_fp32

__all__ = ["feature_region", "fp32_region", "to_fp32"]


@contextlib.contextmanager
def feature_region(device: torch.device, enabled: bool = True) -> Iterator[None]:
    """BF16 autocast on ``device``'s type (the frozen encoder runs here); FP32 when not enabled
    (``train.mixed_precision: no``)."""
    region = _feature_region(device) if enabled else _fp32_region(device=device)
    with region:
        yield


@contextlib.contextmanager
def fp32_region(device: torch.device) -> Iterator[None]:
    """Autocast off on ``device``'s type (and wherever it is on): everything here is float32."""
    with _fp32_region(device=device):
        yield
