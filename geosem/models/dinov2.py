"""Frozen DINOv2 (ViT-L/14 in the paper) through ``transformers`` (the ``models`` extra).

Weights come from a local folder only (``from_pretrained(path, local_files_only=True)``);
``encoder.hf_config`` instead builds a randomly initialised model from ``Dinov2Config`` kwargs
(tests, benchmarks). Appearance features are the patch tokens of the last block (after the
final LayerNorm); the radial head reads blocks ``encoder.radial_blocks`` (``hidden_states[i +
1]``, block ``i``'s output). Tokens are reshaped to the ``H/14 x W/14`` grid; transformers
interpolates the position embeddings for non-square (2:1 panorama) inputs.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from torch import nn

from geosem.models.encoder_base import Encoder
from geosem.models.registry import ENCODERS

_EXTRA = "encoder 'dinov2' needs transformers: pip install 'geosem[models]'"


def _transformers():
    try:
        from transformers import Dinov2Config, Dinov2Model
    except ImportError as e:
        raise ImportError(f"{_EXTRA} ({e})") from e
    return Dinov2Config, Dinov2Model


def _as_dict(obj: Any) -> dict[str, Any]:
    if hasattr(obj, "items"):
        try:
            from omegaconf import OmegaConf

            if OmegaConf.is_config(obj):
                return OmegaConf.to_container(obj, resolve=True)
        except ImportError:  # pragma: no cover
            pass
        return dict(obj)
    raise ValueError(f"model.encoder.hf_config must be a mapping of Dinov2Config kwargs, got {obj!r}")


def load_dinov2(cfg: Any) -> nn.Module:
    """A ``Dinov2Model`` from ``cfg.hf_config`` (random, seeded) or the local folder ``cfg.path``."""
    config_cls, model_cls = _transformers()
    if cfg.hf_config:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(int(cfg.init_seed))
            return model_cls(config_cls(**_as_dict(cfg.hf_config)))
    if not str(cfg.path):
        raise ValueError(
            "model.encoder.path is empty: set it to a local folder with DINOv2 weights "
            "(config.json + model.safetensors, e.g. facebook/dinov2-large saved with save_pretrained)"
        )
    path = Path(str(cfg.path)).expanduser()
    if not (path / "config.json").is_file():
        raise FileNotFoundError(
            f"model.encoder.path={path}: no config.json there; expected a local DINOv2 folder "
            "saved with save_pretrained (weights are never downloaded)"
        )
    return model_cls.from_pretrained(str(path), local_files_only=True, dtype=torch.float32)


@ENCODERS.register("dinov2")
class Dinov2Encoder(Encoder):
    """Patch tokens of a DINOv2 ViT as ``[B, C, H/14, W/14]`` maps."""

    def __init__(self, cfg: Any) -> None:
        super().__init__(cfg)
        self.vit = load_dinov2(cfg)
        conf = self.vit.config
        self.path = str(cfg.path)
        self.stride = int(conf.patch_size)
        self.out_channels = int(conf.hidden_size)
        self.radial_blocks = [int(i) for i in cfg.radial_blocks]
        bad = [i for i in self.radial_blocks if not 0 <= i < conf.num_hidden_layers]
        if bad:
            raise ValueError(
                f"model.encoder.radial_blocks={self.radial_blocks}: blocks {bad} do not exist; "
                f"this DINOv2 has blocks 0..{conf.num_hidden_layers - 1}"
            )
        self.radial_channels = [self.out_channels] * len(self.radial_blocks)
        self.finish(cfg)

    def reference(self) -> dict[str, str]:
        return {"name": "dinov2", "path": self.path}

    def _grid(self, tokens: torch.Tensor, h: int, w: int) -> torch.Tensor:
        """``[B, 1 + h w, C]`` (CLS first) -> ``[B, C, h, w]``."""
        patches = tokens[:, tokens.shape[1] - h * w :]
        return patches.transpose(1, 2).reshape(tokens.shape[0], -1, h, w).contiguous()

    def features(self, x: torch.Tensor, with_radial: bool) -> dict[str, Any]:
        h, w = x.shape[-2] // self.stride, x.shape[-1] // self.stride
        out = self.vit(pixel_values=x, output_hidden_states=with_radial)
        radial = []
        if with_radial:  # hidden_states[i + 1] is block i's output
            radial = [self._grid(out.hidden_states[i + 1], h, w) for i in self.radial_blocks]
        return {"appearance": self._grid(out.last_hidden_state, h, w), "radial_feats": radial}
