"""GS-FG^2: FG^2 with the radial likelihood as height weights (paper section 3.2, App. B.6.1).

``forward(batch) -> pred`` (contract keys, docs/contracts.md): the shared encoder runs on both
views inside the BF16 feature region and its outputs are cast to float32; lifting, the radial
head, height aggregation, the planar blocks and every head run with autocast off (FP32).
``loss`` and ``predict_pose`` call ``geosem.losses.objective.objective`` and
``geosem.pose.predict.predict_pose`` in the FP32 region. Variants differ by ``model.lifting``
(single sampling, or FG^2's cross-attention for FG^2-dagger), ``model.height_mode``,
``model.projector`` and the loss switches: see ``docs/model.md``.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import torch
from torch import nn

from geosem.geometry import BEVGrid
from geosem.models.encoders import build_encoder
from geosem.models.heads import SatelliteBranch, SemanticHead
from geosem.models.lifting import Lifter, batch_camera
from geosem.models.planar import GroundBranch, GroundProjection
from geosem.models.projectors import build_projector
from geosem.models.radial import RadialHead, radial_likelihood
from geosem.models.regions import feature_region, fp32_region, to_fp32
from geosem.models.registry import BACKENDS, LIFTINGS

RADIAL_KEYS = ("surface_logit", "radial_logits", "depth_mean", "depth_std")


def bev_grid(cfg_grid: Any) -> BEVGrid:
    """``BEVGrid`` from ``model.grid`` (a DictConfig or a GridConfig), with its values checked."""
    keys = ("n", "extent", "n_z", "z_min", "z_max", "front_only")
    if dataclasses.is_dataclass(cfg_grid):
        cfg_grid = dataclasses.asdict(cfg_grid)
    g = BEVGrid(**{k: cfg_grid[k] for k in keys if k in cfg_grid})
    if g.n < 2 or g.n_z < 1 or g.extent <= 0 or g.z_max < g.z_min:
        raise ValueError(f"model.grid: need n >= 2, n_z >= 1, extent > 0, z_max >= z_min; got {g}")
    return g


def _full_config(cfg_model: Any) -> Any:
    """A full default config carrying this model section (for ``loss`` / ``predict_pose``)."""
    from omegaconf import OmegaConf

    from geosem.config import Config

    return OmegaConf.merge(OmegaConf.structured(Config), {"model": cfg_model})


def check_images(batch: dict) -> None:
    """A ValueError unless ``batch["grd"]`` and ``batch["sat"]`` are ``[B, 3, H, W]`` tensors."""
    for key in ("grd", "sat"):
        if key not in batch or not torch.is_tensor(batch[key]) or batch[key].dim() != 4:
            raise ValueError(f"batch['{key}'] must be a [B, 3, H, W] tensor; keys: {sorted(batch)}")


@BACKENDS.register("fg2")
class GSFG2(nn.Module):
    """FG^2-family model: ``GSFG2(cfg.model, cfg)``; ``cfg`` (the full config) feeds the losses."""

    gate_key: str | None = None  # pred key gating the planar blocks (GS-ViewBridge: mass_grd)

    def __init__(self, cfg_model: Any, cfg: Any = None) -> None:
        super().__init__()
        self.cfg = cfg if cfg is not None else _full_config(cfg_model)
        m = self.cfg.model
        self.grid = bev_grid(m.grid)
        self.encoder = build_encoder(m.encoder)
        self.feature_cache = None
        if bool(m.encoder.cache):
            from geosem.models.featcache import FeatureCache

            self.feature_cache = FeatureCache(self.encoder, str(m.encoder.cache_dir))
        c, d = self.encoder.out_channels, int(m.descriptor_dim)
        self.lifter = Lifter(self.grid, m.lift_chunk, m.lift_checkpoint)
        self.lifting = LIFTINGS.get(str(m.lifting), "model.lifting")(m, c, self.grid)
        self.radial_max_m = float(m.radial_max_m)
        self.radial = None
        if self.lifting.needs_radial or m.radial_head:
            self.radial = RadialHead(
                self.encoder.radial_channels, m.radial_hidden, m.radial_bins, m.radial_max_m
            )
        if self.lifting.has_context:  # FG^2's blocks: straight to the projection
            self.ground = GroundProjection(build_projector(m, "grd", c))
        else:
            self.ground = GroundBranch(
                c, self.grid.shape, m.planar_dim, m.planar_blocks, m.planar_heads, m.planar_ffn_ratio,
                build_projector(m, "grd", m.planar_dim),
            )
        self.sat = SatelliteBranch(self.grid.n, build_projector(m, "sat", c))
        # the semantic head feeds the semantic loss only: without it, it would never learn
        self.semantic = SemanticHead(d, m.semantic_hidden, m.num_classes) if self.cfg.loss.semantic else None
        self.unused_modules = {} if self.semantic is not None else {
            "semantic": "loss.semantic=false: the semantic head feeds only the semantic loss"}
        self.dustbin = nn.Parameter(torch.tensor(float(m.dustbin_init)))
        self.bf16 = str(self.cfg.train.mixed_precision) == "bf16"

    # ------------------------------------------------------------ features
    def encode(self, images: torch.Tensor, with_radial: bool = True, wrap: bool = False,
               rolls: torch.Tensor | None = None) -> dict[str, Any]:
        """The shared encoder in the feature region; outputs cast to float32 after it. ``wrap``:
        360-degree panoramas (circular padding for roll-equivariant encoders); ``rolls``: their
        roll in columns, for the feature cache (``model.encoder.cache``)."""
        with feature_region(images.device, self.bf16):
            if self.feature_cache is not None:
                out = self.feature_cache.features(images, with_radial, wrap, rolls)
            else:
                out = self.encoder(images, with_radial, wrap=wrap)
        radial = [f.float() for f in out["radial_feats"]]
        return {"appearance": out["appearance"].float(), "radial_feats": radial}

    def radial_outputs(self, feats: dict[str, Any], lg) -> dict[str, torch.Tensor]:
        """Radial head maps and the likelihood ``ell [B, rows, n, n_z]`` (zero at invalid queries)."""
        return self.likelihood(self.radial(feats["radial_feats"], wrap=lg.wrap), lg)

    def likelihood(self, r: dict[str, torch.Tensor], lg) -> dict[str, torch.Tensor]:
        """Eq. radial-weight: radial head outputs ``r`` sampled at ``pi(q)`` -> ``ell``."""
        maps = torch.cat([torch.sigmoid(r["surface_logit"]), r["radial_probs"]], dim=1)
        sampled = self.lifter.lift(maps, lg)  # [B, 1 + R, rows, n, n_z]
        b, n_z = sampled.shape[0], self.grid.n_z
        flat = sampled.reshape(b, sampled.shape[1], -1)
        ell = radial_likelihood(flat[:, 0], flat[:, 1:], self.lifter.radius.reshape(-1), self.radial_max_m)
        out = {k: r[k] for k in RADIAL_KEYS}
        out["likelihood"] = ell.reshape(b, *self.grid.shape, n_z)
        return out

    def ground_bev(self, feats: dict[str, Any], batch: dict) -> dict[str, torch.Tensor]:
        """The lifting (``model.lifting``): ``bev [B, C, rows, n]``, ``weights``, ``valid_grd`` (+ radial)."""
        feat = feats["appearance"]
        lg = self.lifter.grid_for(batch, tuple(feat.shape[-2:]), feat.shape[0])
        out = self.radial_outputs(feats, lg) if self.radial is not None else {}
        bev, w = self.lifting(self.lifter, feat, lg, out.get("likelihood"))
        out.update(weights=w, valid_grd=lg.valid.any(dim=-1), bev=bev)
        return out

    def forward(self, batch: dict) -> dict[str, torch.Tensor]:
        check_images(batch)
        grd, sat = batch["grd"], batch["sat"]
        pano = batch_camera(batch) == "equirect"
        if getattr(self.encoder, "oracle", False):  # diagnostic upper bound (encoder oracle_sem)
            f_grd = self.encoder.from_targets(batch["tgt_grd_sem"], self.radial is not None)
            f_sat = self.encoder.from_targets(batch["tgt_sat_sem"], False)
        else:
            f_grd = self.encode(grd, self.radial is not None, wrap=pano, rolls=batch.get("grd_roll_cols"))
            f_sat = self.encode(sat, with_radial=False)
        with fp32_region(grd.device):
            pred = self.ground_bev(f_grd, batch)
            bev = pred.pop("bev")
            gate = {} if self.gate_key is None else {"gate": pred[self.gate_key]}
            pred["desc_grd"] = self.ground(bev, **gate)
            pred["desc_sat"] = self.sat(f_sat["appearance"])
            if self.semantic is not None:
                pred["sem_logits_grd"] = self.semantic(pred["desc_grd"])
                pred["sem_logits_sat"] = self.semantic(pred["desc_sat"])
            n = self.grid.n
            pred["valid_sat"] = torch.ones(sat.shape[0], n, n, dtype=torch.bool, device=sat.device)
            pred["dustbin"] = self.dustbin
        return pred

    # ------------------------------------------------------ loss and pose
    def loss(self, pred: dict, batch: dict) -> dict[str, torch.Tensor]:
        from geosem.losses.objective import objective

        with fp32_region(self.dustbin.device):
            return objective(to_fp32(pred), batch, self.cfg)

    def predict_pose(self, pred: dict, batch: dict, ransac: bool, generator: torch.Generator | None = None):
        from geosem.pose.predict import predict_pose

        with fp32_region(self.dustbin.device), torch.no_grad():
            return predict_pose(to_fp32(pred), batch, self.cfg, ransac, generator)

    # ---------------------------------------------------------- checkpoints
    def _frozen_prefixes(self) -> tuple[str, ...]:
        return () if self.encoder.trainable else ("encoder.",)

    def trainable_state_dict(self) -> dict[str, torch.Tensor]:
        """Every tensor except the frozen encoder's (recorded by :meth:`encoder_reference`)."""
        skip = self._frozen_prefixes()
        return {k: v for k, v in self.state_dict().items() if not (skip and k.startswith(skip))}

    def load_trainable_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Load :meth:`trainable_state_dict` output; missing or unexpected keys are an error."""
        expected = set(self.trainable_state_dict())
        missing, unexpected = sorted(expected - set(state)), sorted(set(state) - expected)
        if missing or unexpected:
            raise ValueError(
                f"checkpoint does not fit this model: missing {missing[:8]}, unexpected {unexpected[:8]}"
            )
        self.load_state_dict(state, strict=False)

    def encoder_reference(self) -> dict[str, str]:
        """What the checkpoint records about the encoder instead of its frozen weights."""
        ref = dict(self.encoder.reference())
        ref["trainable"] = str(self.encoder.trainable)
        return ref
