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

from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from geosem.models.encoder_base import IMAGENET_MEAN, IMAGENET_STD, Encoder  # noqa: F401  (re-exported)
from geosem.models.registry import ENCODERS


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
