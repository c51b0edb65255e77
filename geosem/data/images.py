"""Images of a batch: uint8 on the host, float32 in [0, 1] on the device (docs/contracts.md).

The loaders put ``grd`` / ``sat`` into the batch as uint8 ``[3, H, W]`` (a quarter of the bytes
of float32 to build, collate, pin and copy); the conversion runs after the copy to the device
(:func:`float_images`, called by ``geosem.train.evaluate.to_device``), and ImageNet
normalisation inside the encoder (``model.encoder.imagenet_norm``). Every encoder also accepts
uint8 itself (:func:`unit_float`), so a batch that skipped ``to_device`` gives the same result.
"""

from __future__ import annotations

import torch

IMAGE_KEYS = ("grd", "sat")


def unit_float(img: torch.Tensor) -> torch.Tensor:
    """uint8 ``[..., H, W]`` in [0, 255] -> float32 in [0, 1] on its device; other dtypes unchanged."""
    if img.dtype == torch.uint8:
        return img.float().div_(255.0)
    return img


def float_images(batch: dict) -> dict:
    """``batch`` with its ``grd`` / ``sat`` images as float32 in [0, 1] (a shallow copy if any changed)."""
    if not any(torch.is_tensor(batch.get(k)) and batch[k].dtype == torch.uint8 for k in IMAGE_KEYS):
        return batch
    return {k: unit_float(v) if k in IMAGE_KEYS and torch.is_tensor(v) else v for k, v in batch.items()}
