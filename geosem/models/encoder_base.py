"""The :class:`Encoder` interface every image encoder implements (``geosem.models.encoders``).

A floor below the encoders: ``encoders`` (the small CNNs, :func:`~geosem.models.encoders.build_encoder`)
and ``dinov2`` both build on it, and ``build_encoder`` imports ``dinov2`` to register it.
"""

from __future__ import annotations

import contextlib
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from geosem.data.images import unit_float

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
INPUT_NORMS = ("fg2_unit", "imagenet")  # model.encoder.input_norm (docs/model.md "Encoders")


class Encoder(nn.Module):
    """Base class: input checks, stride fitting, normalisation, freezing."""

    stride: int = 1
    out_channels: int = 0
    radial_channels: list[int]

    def __init__(self, cfg: Any) -> None:
        super().__init__()
        self.input_norm = str(cfg.input_norm)
        if self.input_norm not in INPUT_NORMS:
            raise ValueError(f"model.encoder.input_norm={self.input_norm!r}; known: {', '.join(INPUT_NORMS)}")
        self.trainable = bool(cfg.trainable)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def finish(self, cfg: Any) -> None:
        """Check the configured channels and freeze unless trainable (call at the end of __init__)."""
        if int(cfg.channels) != self.out_channels:
            raise ValueError(
                f"model.encoder.channels={cfg.channels} but encoder '{cfg.name}' outputs "
                f"{self.out_channels} channels; set model.encoder.channels: {self.out_channels}"
            )
        if not self.trainable:
            for p in self.parameters():
                p.requires_grad_(False)
            self.eval()

    def train(self, mode: bool = True) -> Encoder:
        return super().train(mode and self.trainable)

    def reference(self) -> dict[str, str]:
        """What a checkpoint records instead of frozen weights."""
        return {"name": type(self).__name__}

    roll_equivariant: bool = False  # exactly equivariant to circular rolls by `stride` pixels

    def forward(self, images: torch.Tensor, with_radial: bool = True, wrap: bool = False) -> dict[str, Any]:
        """``wrap``: a 360-degree panorama (roll-equivariant encoders pad its width circularly)."""
        if images.dim() != 4 or images.shape[1] != 3:
            raise ValueError(f"encoder input must be [B, 3, H, W] in [0, 1], got {list(images.shape)}")
        # uint8 from the loader: converted here, on the device
        x = self.normalise(self._fit_stride(unit_float(images)))
        grad = contextlib.nullcontext() if self.trainable else torch.no_grad()
        with grad:
            if self.roll_equivariant:
                return self.features(x, with_radial, wrap=wrap)
            return self.features(x, with_radial)

    def normalise(self, x: torch.Tensor) -> torch.Tensor:
        """``[B, 3, H, W]`` in ``[0, 1]`` -> what the network reads (``model.encoder.input_norm``):
        ``fg2_unit`` the image as it is (FG^2's code feeds DINOv2 the unnormalised ``[0, 1]``
        image: ``Resize`` + ``ToTensor``, no ``Normalize``), ``imagenet`` ImageNet mean / std."""
        if self.input_norm == "imagenet":
            return (x - self.mean.to(x)) / self.std.to(x)
        return x

    def _fit_stride(self, x: torch.Tensor) -> torch.Tensor:
        s = self.stride
        h, w = x.shape[-2:]
        if h % s == 0 and w % s == 0:
            return x
        size = (max(s, round(h / s) * s), max(s, round(w / s) * s))
        return F.interpolate(x, size=size, mode="bilinear", align_corners=False)

    def features(self, x: torch.Tensor, with_radial: bool) -> dict[str, Any]:
        raise NotImplementedError
