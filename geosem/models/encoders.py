"""Image encoders behind one interface (both views share one encoder, as in FG^2).

``Encoder.forward(images [B, 3, H, W] in [0, 1]) -> {"appearance": [B, C, h, w],
"radial_feats": list of [B, C', h, w]}``. Inputs whose size is not a multiple of the encoder
stride are resized (bilinear) to the nearest multiple, so the feature map always covers the
whole image (the lifting relies on it). ImageNet normalisation happens inside when
``encoder.imagenet_norm``. A frozen encoder (the default) has ``requires_grad=False`` and stays
in eval mode whatever ``.train()`` is called with; the model runs it inside the BF16 feature
region and casts its outputs to float32 afterwards.
"""

from __future__ import annotations

import contextlib
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from geosem.models.registry import ENCODERS

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class Encoder(nn.Module):
    """Base class: input checks, stride fitting, normalisation, freezing."""

    stride: int = 1
    out_channels: int = 0
    radial_channels: list[int]

    def __init__(self, cfg: Any) -> None:
        super().__init__()
        self.imagenet_norm = bool(cfg.imagenet_norm)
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

    def forward(self, images: torch.Tensor, with_radial: bool = True) -> dict[str, Any]:
        if images.dim() != 4 or images.shape[1] != 3:
            raise ValueError(f"encoder input must be [B, 3, H, W] in [0, 1], got {list(images.shape)}")
        x = self._fit_stride(images)
        if self.imagenet_norm:
            x = (x - self.mean.to(x)) / self.std.to(x)
        grad = contextlib.nullcontext() if self.trainable else torch.no_grad()
        with grad:
            return self.features(x, with_radial)

    def _fit_stride(self, x: torch.Tensor) -> torch.Tensor:
        s = self.stride
        h, w = x.shape[-2:]
        if h % s == 0 and w % s == 0:
            return x
        size = (max(s, round(h / s) * s), max(s, round(w / s) * s))
        return F.interpolate(x, size=size, mode="bilinear", align_corners=False)

    def features(self, x: torch.Tensor, with_radial: bool) -> dict[str, Any]:
        raise NotImplementedError


def _seeded_init(module: nn.Module, seed: int) -> None:
    """Deterministic Kaiming init of every conv from ``seed`` (independent of the global RNG)."""
    gen = torch.Generator().manual_seed(int(seed))
    for m in module.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, nonlinearity="relu", generator=gen)
            if m.bias is not None:
                nn.init.zeros_(m.bias)


def _conv_block(c_in: int, c_out: int, stride: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1), nn.GroupNorm(8, c_out), nn.GELU()
    )


@ENCODERS.register("cnn_small")
class CNNSmall(Encoder):
    """Four 3x3 conv blocks (strides 2, 2, 2, 1; 32-48-64-64 channels) and a 1x1 projection.

    For CPU configs. Frozen by default like DINOv2, but a *random* frozen CNN is a weak feature
    extractor, so the CPU demo configs set ``encoder.trainable: true``. The radial head reads
    the outputs of blocks 3 and 4 (stride 8, 64 channels).
    """

    stride = 8

    def __init__(self, cfg: Any) -> None:
        super().__init__(cfg)
        self.blocks = nn.ModuleList(
            [_conv_block(3, 32, 2), _conv_block(32, 48, 2), _conv_block(48, 64, 2), _conv_block(64, 64, 1)]
        )
        self.proj = nn.Conv2d(64, int(cfg.channels), 1)
        self.out_channels = int(cfg.channels)
        self.radial_channels = [64, 64]
        _seeded_init(self, cfg.init_seed)
        self.finish(cfg)

    def features(self, x: torch.Tensor, with_radial: bool) -> dict[str, Any]:
        outs = []
        for block in self.blocks:
            x = block(x)
            outs.append(x)
        return {"appearance": self.proj(x), "radial_feats": outs[2:] if with_radial else []}


@ENCODERS.register("pointwise")
class Pointwise(Encoder):
    """2x2 average pooling and a 1x1 conv: exactly equivariant to whole-column panorama rolls
    by an even number of columns (tests and debugging only)."""

    stride = 2

    def __init__(self, cfg: Any) -> None:
        super().__init__(cfg)
        self.proj = nn.Conv2d(3, int(cfg.channels), 1)
        self.out_channels = int(cfg.channels)
        self.radial_channels = [int(cfg.channels)]
        _seeded_init(self, cfg.init_seed)
        self.finish(cfg)

    def features(self, x: torch.Tensor, with_radial: bool) -> dict[str, Any]:
        f = self.proj(F.avg_pool2d(x, 2))
        return {"appearance": f, "radial_feats": [f] if with_radial else []}


def build_encoder(cfg_encoder: Any) -> Encoder:
    """The encoder named by ``model.encoder.name``."""
    import geosem.models.dinov2  # noqa: F401  (registers 'dinov2'; transformers is imported lazily)

    return ENCODERS.get(str(cfg_encoder.name), "model.encoder.name")(cfg_encoder)
