"""ViewBridge (arXiv 2508.10716, our reconstruction) and GS-ViewBridge (paper App. B.6.2).

Registered as ``model.backend: viewbridge``; ``model.viewbridge.variant`` picks the model
(:func:`build_viewbridge`): ``gs_viewbridge`` (default, :class:`GSViewBridge`) or ``viewbridge``
(:class:`ViewBridge`). Same ``forward / loss / predict_pose`` contract as ``fg2``
(docs/contracts.md). Both share ViewBridge's matching back end: :class:`SimRefiner` refines the
matching logits (``pred['match_logits']``, also read by InfoNCE and the hard negatives) and
:class:`AdaptiveDustbin` predicts one dustbin logit per cell from its descriptor
(``pred['dustbin_sat']``, ``pred['dustbin_grd']``).

GS-ViewBridge differs from :class:`geosem.models.fg2.GSFG2` by:

- height mode ``radial_vertical``: a separate vertical head ``v`` (softmax over the 11 heights of
  each column) times the radial likelihood, ``w = v * ell``, not renormalised;
- the column mass ``m = sum_k w`` gates the ground features before and after the planar blocks
  (:class:`geosem.models.planar.GroundBranch` ``gate``) and weights correspondence sampling
  and alignment (``pred['mass_grd']`` -> ``MatchContext.P_pose``);
- the satellite height loss reads ``v`` (``pred['height_weights']``).

ViewBridge replaces the analytic sampling with learned panorama cross-attention (lifting
``viewbridge_cross_attention``, whose height softmax ``v`` is the visible-surface height
distribution) and adds the :class:`SurfaceModel`: the expected surface height of every column,
its occlusion depth along the camera ray (``geosem.geometry.visibility``) and a visibility
``pred['visibility_grd']`` that gates the ground features before and after the planar blocks
(the BEV projection is constrained to the visible surface). Its pose solvers use ``P`` unweighted
(the mass weighting is GS-ViewBridge's addition); no GeoSem supervision (docs/model.md).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from geosem.geometry.visibility import occlusion_depth
from geosem.matching import NEG, match_scores
from geosem.models.fg2 import GSFG2
from geosem.models.regions import fp32_region
from geosem.models.registry import BACKENDS


class SimRefiner(nn.Module):
    """Similarity refinement by local-global residual correction (ViewBridge's SimRefiner, our design).

    ``S [B, Ns, Ng]`` (logits over ``n_g x n_g`` ground cells) ->
    ``S + gamma * (local(S) + row(S) + col(S))``: ``local`` a two-layer 3x3 convolution over each
    satellite row's ground-grid similarity map (neighbourhood consistency); ``row`` / ``col`` a
    small MLP of each row's / column's (max, mean) over its valid entries (global context);
    ``gamma`` a learned scalar (``model.refiner_scale`` at init). Invalid entries read 0.
    """

    def __init__(self, n_grd: int | tuple[int, int], hidden: int, scale: float) -> None:
        super().__init__()
        self.shape = (int(n_grd), int(n_grd)) if isinstance(n_grd, int) else (int(n_grd[0]), int(n_grd[1]))
        self.local = nn.Sequential(
            nn.Conv2d(1, hidden, 3, padding=1), nn.GELU(), nn.Conv2d(hidden, 1, 3, padding=1)
        )
        self.row = nn.Sequential(nn.Linear(2, hidden), nn.GELU(), nn.Linear(hidden, 1))
        self.col = nn.Sequential(nn.Linear(2, hidden), nn.GELU(), nn.Linear(hidden, 1))
        self.gamma = nn.Parameter(torch.tensor(float(scale)))

    @staticmethod
    def _stats(s: torch.Tensor, valid: torch.Tensor, dim: int) -> torch.Tensor:
        """(max, mean) of ``s`` over ``dim`` where ``valid``: ``[..., 2]``."""
        vf = valid.to(s.dtype)
        mx = torch.where(valid, s, torch.full_like(s, NEG)).amax(dim).clamp_min(-1e4)
        mean = (s * vf).sum(dim) / vf.sum(dim).clamp_min(1.0)
        return torch.stack([mx, mean], dim=-1)

    def forward(self, logits: torch.Tensor, valid_sat: torch.Tensor, valid_grd: torch.Tensor) -> torch.Tensor:
        """``logits [B, Ns, Ng]``, ``valid_sat [B, Ns]``, ``valid_grd [B, Ng]`` -> ``[B, Ns, Ng]``."""
        b, ns, ng = logits.shape
        if ng != self.shape[0] * self.shape[1]:
            raise ValueError(f"SimRefiner: {ng} ground cells, expected {self.shape[0]} x {self.shape[1]} "
                             "(model.grid.n, front_only)")
        valid = valid_sat[:, :, None] & valid_grd[:, None, :]
        s = torch.where(valid, logits, torch.zeros_like(logits))
        local = self.local(s.reshape(b * ns, 1, *self.shape)).reshape(b, ns, ng)
        row = self.row(self._stats(s, valid, 2))  # [B, Ns, 1]
        col = self.col(self._stats(s, valid, 1)).transpose(1, 2)  # [B, 1, Ng]
        return logits + self.gamma * (local + row + col)


class AdaptiveDustbin(nn.Module):
    """Per-cell dustbin logits from the descriptors: ``bias + MLP(d)``; ``[B, D, n, n]`` -> ``[B, n*n]``.

    The last layer starts near zero (std 1e-3), so at init every cell's dustbin is close to the
    learned scalar ``bias`` (``model.dustbin_init``), i.e. FG^2's dustbin."""

    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, 1))
        nn.init.normal_(self.mlp[-1].weight, std=1e-3)
        nn.init.zeros_(self.mlp[-1].bias)

    def forward(self, desc: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        return self.mlp(desc.flatten(2).transpose(1, 2)).squeeze(-1) + bias


class SurfaceModel(nn.Module):
    """ViewBridge's Surface Model (our reconstruction): visible-surface height and visibility.

    ``v [B, n, n, n_z]`` (a distribution over the query heights of each column), ``valid [B, n, n]``
    -> ``height [B, n, n]`` = ``sum_k v z_k / sum_k v`` (metres, relative to the camera; the lowest
    query height ``z_min`` in an invalid column, so that it never hides another), ``occlusion
    [B, n, n]`` (``geosem.geometry.visibility.occlusion_depth``, clamped at -1e3 m) and
    ``visibility = sigmoid((margin - occlusion) / T)`` (0 in invalid columns). No learned
    parameters: the heights are learned through ``v``."""

    def __init__(self, grid: Any, samples: int, margin_m: float, temperature_m: float) -> None:
        super().__init__()
        if int(samples) < 1 or not float(temperature_m) > 0:
            raise ValueError(
                "model.viewbridge: surface_samples must be >= 1 and surface_temperature_m > 0, "
                f"got {samples}, {temperature_m}"
            )
        self.grid, self.samples = grid, int(samples)
        self.margin, self.temperature = float(margin_m), float(temperature_m)
        self.register_buffer("z", grid.heights(), persistent=False)

    def forward(self, v: torch.Tensor, valid: torch.Tensor) -> dict[str, torch.Tensor]:
        mass = v.sum(-1)
        height = (v * self.z.to(v.dtype)).sum(-1) / mass.clamp_min(1e-6)
        height = torch.where(valid, height, torch.full_like(height, float(self.grid.z_min)))
        occ = occlusion_depth(height, self.grid, self.samples).clamp_min(-1e3)
        vis = torch.sigmoid((self.margin - occ) / self.temperature) * valid.to(v.dtype)
        return {"surface_height": height, "occlusion_grd": occ, "visibility_grd": vis}


VARIANTS = ("gs_viewbridge", "viewbridge")


def _require(cfg_model: Any, name: str, lifting: str, mode: str) -> None:
    got = (str(cfg_model.lifting), str(cfg_model.height_mode))
    if got != (lifting, mode):
        raise ValueError(
            f"model.backend 'viewbridge' with model.viewbridge.variant '{name}' needs model.lifting "
            f"'{lifting}' and model.height_mode '{mode}'; got lifting {got[0]!r}, height_mode {got[1]!r}"
        )


class GSViewBridge(GSFG2):
    """GS-ViewBridge: ``GSViewBridge(cfg.model, cfg)``; needs ``lifting: sample`` and
    ``height_mode: radial_vertical``."""

    variant = "gs_viewbridge"
    gate_key = "mass_grd"  # the pred key gating the planar blocks

    def __init__(self, cfg_model: Any, cfg: Any = None) -> None:
        _require(cfg_model, self.variant, "sample", "radial_vertical")
        super().__init__(cfg_model, cfg)
        self._build_back_end()

    def _build_back_end(self) -> None:
        m = self.cfg.model
        self.temperature = float(m.temperature)
        self.refiner = SimRefiner(self.grid.shape, int(m.refiner_hidden), float(m.refiner_scale))
        self.dustbin_head = AdaptiveDustbin(int(m.descriptor_dim), int(m.dustbin_hidden))

    def ground_bev(self, feats: dict[str, Any], batch: dict) -> dict[str, torch.Tensor]:
        """``w = v * ell`` lifting: ``bev``, ``weights`` (w), ``height_weights`` (v), ``mass_grd``."""
        feat = feats["appearance"]
        lg = self.lifter.grid_for(batch, tuple(feat.shape[-2:]), feat.shape[0])
        out = self.radial_outputs(feats, lg)
        v, w = self.lifting.aggregator.parts(self.lifter, feat, lg, out["likelihood"])
        bev = self.lifter.weighted_sum(feat, lg, w)
        out.update(weights=w, height_weights=v, mass_grd=w.sum(-1), valid_grd=lg.valid.any(dim=-1), bev=bev)
        return out

    def forward(self, batch: dict) -> dict[str, torch.Tensor]:
        """GS-FG^2's forward (ground descriptors gated by ``pred[gate_key]``), then the similarity
        refinement and the adaptive dustbin."""
        pred = super().forward(batch)
        with fp32_region(batch["grd"].device):
            raw = match_scores(pred["desc_sat"].flatten(2), pred["desc_grd"].flatten(2), self.temperature)
            valid_sat, valid_grd = pred["valid_sat"].flatten(1), pred["valid_grd"].flatten(1)
            pred["match_logits"] = self.refiner(raw, valid_sat, valid_grd)
            pred["dustbin_sat"] = self.dustbin_head(pred["desc_sat"], self.dustbin)
            pred["dustbin_grd"] = self.dustbin_head(pred["desc_grd"], self.dustbin)
        return pred


class ViewBridge(GSViewBridge):
    """ViewBridge as published (our reconstruction): ``ViewBridge(cfg.model, cfg)``; needs
    ``lifting: viewbridge_cross_attention`` and ``height_mode: learned_softmax``."""

    variant = "viewbridge"
    gate_key = "visibility_grd"

    def __init__(self, cfg_model: Any, cfg: Any = None) -> None:
        _require(cfg_model, self.variant, "viewbridge_cross_attention", "learned_softmax")
        GSFG2.__init__(self, cfg_model, cfg)
        self._build_back_end()
        vb = self.cfg.model.viewbridge
        self.surface = SurfaceModel(
            self.grid, int(vb.surface_samples), float(vb.surface_margin_m), float(vb.surface_temperature_m)
        )

    def ground_bev(self, feats: dict[str, Any], batch: dict) -> dict[str, torch.Tensor]:
        """Learned lifting + Surface Model: ``bev``, ``weights`` = ``height_weights`` (v),
        ``surface_height``, ``occlusion_grd``, ``visibility_grd``, ``valid_grd``."""
        feat = feats["appearance"]
        lg = self.lifter.grid_for(batch, tuple(feat.shape[-2:]), feat.shape[0])
        out = self.radial_outputs(feats, lg) if self.radial is not None else {}
        bev, v = self.lifting(self.lifter, feat, lg, None)
        valid = lg.valid.any(dim=-1)
        out.update(self.surface(v, valid))
        out.update(weights=v, height_weights=v, valid_grd=valid, bev=bev)
        return out


_MODELS = {"gs_viewbridge": GSViewBridge, "viewbridge": ViewBridge}


@BACKENDS.register("viewbridge")
def build_viewbridge(cfg_model: Any, cfg: Any = None) -> GSViewBridge:
    """The ``model.viewbridge.variant`` model (an unknown variant fails with the valid ones)."""
    section = getattr(cfg_model, "viewbridge", None)
    variant = "gs_viewbridge" if section is None else str(section.variant)
    if variant not in _MODELS:
        raise ValueError(f"unknown model.viewbridge.variant '{variant}'; known: {', '.join(VARIANTS)}")
    return _MODELS[variant](cfg_model, cfg)
