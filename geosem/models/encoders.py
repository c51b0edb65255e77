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


class _CircConv(nn.Module):
    """3x3 convolution, GroupNorm, GELU; padded circularly along the width when ``wrap`` (a
    360-degree panorama) and with zeros otherwise (rows; tiles and pinhole images)."""

    def __init__(self, c_in: int, c_out: int, stride: int, dilation: int = 1) -> None:
        super().__init__()
        self.pad = dilation
        self.conv = nn.Conv2d(c_in, c_out, 3, stride=stride, dilation=dilation)
        self.norm = nn.GroupNorm(8, c_out)

    def forward(self, x: torch.Tensor, wrap: bool) -> torch.Tensor:
        p = self.pad
        x = F.pad(x, (p, p, 0, 0), mode="circular" if wrap else "constant")
        x = F.pad(x, (0, 0, p, p))
        return F.gelu(self.norm(self.conv(x)))


@ENCODERS.register("cnn_circ")
class CNNCirc(Encoder):
    """A small stride-8 CNN that is exactly equivariant to circular panorama rolls by whole
    multiples of 8 pixels (``roll_equivariant``): every convolution pads the width circularly
    for panoramas, GroupNorm pools over the whole map. Five 3x3 blocks (strides 2, 2, 2, 1, 1;
    the last dilated by 2; 32-48-64-64-64 channels) and a 1x1 projection; the radial head reads
    the projected map. Frozen and loaded from ``model.encoder.path`` (a ``geosem
    pretrain-encoder`` output: ``encoder.safetensors``), or random from ``init_seed`` when the
    path is empty. This equivariance is what lets the feature cache (``model.encoder.cache``)
    serve any roll from ``stride`` cached sub-column offsets (docs/model.md)."""

    stride = 8
    roll_equivariant = True

    def __init__(self, cfg: Any) -> None:
        super().__init__(cfg)
        self.blocks = nn.ModuleList([
            _CircConv(3, 32, 2), _CircConv(32, 48, 2), _CircConv(48, 64, 2),
            _CircConv(64, 64, 1), _CircConv(64, 64, 1, dilation=2),
        ])
        self.proj = nn.Conv2d(64, int(cfg.channels), 1)
        self.out_channels = int(cfg.channels)
        self.radial_channels = [int(cfg.channels)]
        self.path = str(cfg.path)
        self.weights_sha256 = ""
        _seeded_init(self, cfg.init_seed)
        if self.path:
            self.load_weights(self.path)
        self.finish(cfg)

    def load_weights(self, path: str) -> None:
        """Load ``encoder.safetensors`` (a file, or the folder holding it) written by
        ``geosem pretrain-encoder``; a shape or key mismatch names the file."""
        import hashlib
        from pathlib import Path

        from safetensors.torch import load_file

        f = Path(path).expanduser()
        f = f / "encoder.safetensors" if f.is_dir() else f
        if not f.is_file():
            raise FileNotFoundError(
                f"model.encoder.path={path}: no encoder.safetensors there; write one with "
                "`geosem pretrain-encoder` (docs/model.md) or leave the path empty for a random encoder"
            )
        state = load_file(str(f))
        try:
            missing, unexpected = self.load_state_dict(state, strict=False)
        except RuntimeError as e:  # a shape mismatch
            raise ValueError(f"{f}: does not fit encoder 'cnn_circ' with channels={self.out_channels}: "
                             f"{str(e).splitlines()[-1].strip()}") from None
        if missing or unexpected:
            raise ValueError(f"{f}: does not fit encoder 'cnn_circ' with channels={self.out_channels}: "
                             f"missing {missing[:4]}, unexpected {unexpected[:4]}")
        self.weights_sha256 = hashlib.sha256(f.read_bytes()).hexdigest()

    def reference(self) -> dict[str, str]:
        return {"name": "cnn_circ", "path": self.path, "weights_sha256": self.weights_sha256}

    def features(self, x: torch.Tensor, with_radial: bool, wrap: bool = False) -> dict[str, Any]:
        for block in self.blocks:
            x = block(x, wrap)
        f = self.proj(x)
        return {"appearance": f, "radial_feats": [f] if with_radial else []}


@ENCODERS.register("oracle_sem")
class OracleSemantics(Encoder):
    """Diagnostic upper bound, never a method: the "features" of each view are its exact
    semantic targets (``tgt_grd_sem`` / ``tgt_sat_sem``: paved, building, vegetation and a fourth
    channel ``1 - sum``, i.e. sky / other), area-averaged onto the stride-8 grid a real encoder
    would give, zero-padded to ``channels`` (so any lifting width works). The lifting,
    projector, matcher and solver are the model's own and are trained as usual, so a model with
    this encoder bounds what perfect class features can reach.
    ``forward`` on images is refused; the model calls :meth:`from_targets`."""

    stride = 8
    oracle = True

    def __init__(self, cfg: Any) -> None:
        super().__init__(cfg)
        self.out_channels = int(cfg.channels)
        self.radial_channels = [self.out_channels]
        if self.out_channels < 4:
            raise ValueError(f"model.encoder.name=oracle_sem needs model.encoder.channels >= 4, "
                             f"got {cfg.channels}")
        if self.trainable:
            raise ValueError("model.encoder.name=oracle_sem has nothing to train: "
                             "set model.encoder.trainable=false")
        self.finish(cfg)

    def from_targets(self, sem: torch.Tensor, with_radial: bool) -> dict[str, Any]:
        sem = sem.float()
        x = torch.cat([sem, (1.0 - sem.sum(1, keepdim=True)).clamp(min=0.0)], dim=1)
        h, w = x.shape[-2:]
        f = F.adaptive_avg_pool2d(x, (max(1, round(h / 8)), max(1, round(w / 8))))
        f = F.pad(f, (0, 0, 0, 0, 0, self.out_channels - 4))
        return {"appearance": f, "radial_feats": [f] if with_radial else []}

    def features(self, x: torch.Tensor, with_radial: bool) -> dict[str, Any]:
        raise ValueError("encoder 'oracle_sem' reads the batch's semantic targets, not images")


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
