"""The full training objective (paper eq. total-loss) as a function of ``(pred, batch, cfg)``.

``L = L_base + lambda_g L_geom + lambda_s L_semantic + lambda_h L_HN``; every term is returned
separately (FP32 scalars). ``cfg.loss.geometry / semantic / hard_negative`` switch the added
terms: a term that is off is absent from the dict and its targets are not read. The ground
radial-head terms (surface, radial_dist, depth, uncertainty) are skipped (absent) for a
variant whose ``pred`` has no radial head (none of ``surface_logit, radial_logits,
depth_mean, depth_std``); the height term is always part of ``L_geom``.

Random draws (the correspondences of the training-time Procrustes): with ``generator`` given,
from it; else, when the batch carries ``_draw_seed [B]`` (the trainer sets it from the run seed,
the global step and each sample's dataset index), from one generator per sample; else from
torch's global generator. Every pooled ratio is over the global batch inside
:func:`geosem.losses.reduce.global_batch` (docs/training.md lists the normalisation of each term).
"""

from __future__ import annotations

import torch

from geosem.geometry import SE2
from geosem.losses.base import infonce_loss, vce_loss
from geosem.losses.bev_targets import lift_grd_to_bev, sat_to_grid, warp_grd_to_sat
from geosem.losses.config import HEIGHT_TARGETS
from geosem.losses.geometry import (
    ground_depth_losses,
    height_loss,
    height_target_camera,
    height_under_camera,
)
from geosem.losses.hard_negative import bilinear_neighbours, directional_hn, gather_cells, semantic_class
from geosem.losses.reduce import sample_generators
from geosem.losses.semantic import js_divergence, macro_soft_ce
from geosem.pose.predict import MatchContext, match_context, require, sampled_procrustes

RADIAL_KEYS = ("surface_logit", "radial_logits", "depth_mean", "depth_std")


def required_targets(cfg) -> set[str]:
    """Target kinds (``grd_depth``, ``sat_height``, ``grd_sem``, ``sat_sem``) the enabled terms need."""
    kinds: set[str] = set()
    if cfg.loss.geometry:
        kinds |= {"grd_depth", "sat_height"}
    if cfg.loss.semantic or cfg.loss.hard_negative:
        kinds |= {"grd_depth", "grd_sem", "sat_sem"}  # ground semantics are lifted with the depth
    if str(cfg.model.encoder.name) == "oracle_sem":  # the diagnostic encoder reads them as features
        kinds |= {"grd_sem", "sat_sem"}
    return kinds


def _camera(batch):
    """``'equirect'`` or the pinhole ``K [B, 3, 3]`` of a batch (one camera model per batch)."""
    cams = require(batch, "camera", "batch")
    cams = [cams] if isinstance(cams, str) else list(cams)
    if set(cams) == {"equirect"}:
        return "equirect"
    if set(cams) == {"pinhole"}:
        return require(batch, "K", "batch").float()
    raise ValueError(f"batch['camera']: expected all 'equirect' or all 'pinhole', got {sorted(set(cams))}")


def _float_pred(pred) -> dict:
    return {k: v.float() if torch.is_tensor(v) and v.is_floating_point() else v for k, v in pred.items()}


class _Lifted:
    """Ground semantics lifted to the BEV grid (computed once, shared by CE, JS and HN)."""

    def __init__(self, batch, ctx: MatchContext):
        depth = require(batch, "tgt_grd_depth", "batch")
        valid = require(batch, "tgt_grd_depth_valid", "batch")
        sem = require(batch, "tgt_grd_sem", "batch")
        self.Y, self.vis = lift_grd_to_bev(sem, depth, valid, _camera(batch), ctx.grid)
        self.Y_sat = sat_to_grid(require(batch, "tgt_sat_sem", "batch"), ctx.n_sat, mode="area")


def base_terms(ctx: MatchContext, T_gt: SE2, cfg, generator) -> dict[str, torch.Tensor]:
    T_hat, ok, idx_s, idx_g, w = sampled_procrustes(ctx, cfg.model.num_correspondences, generator)
    vce = vce_loss(T_hat, T_gt, ok, cfg.loss.vce_points, cfg.loss.vce_extent_m, cfg.loss.vce_frame)
    nce = infonce_loss(ctx, T_gt, idx_s, idx_g, w)
    return {"vce": vce, "infonce": nce, "base": vce + cfg.loss.beta * nce}


def _height_target(batch, height, ctx: MatchContext, T_gt: SE2, cfg) -> torch.Tensor | None:
    """The satellite-grid height target of ``loss.height_target`` (None: the paper's)."""
    mode = str(cfg.loss.height_target)
    if mode not in HEIGHT_TARGETS:
        raise ValueError(f"unknown loss.height_target {mode!r}; known: {', '.join(HEIGHT_TARGETS)}")
    if mode == "paper":
        return None
    h_cam = height_under_camera(height, T_gt.t, ctx.canvas)
    cam = require(batch, "cam_height_m", "batch")
    return height_target_camera(height, ctx.n_sat, ctx.grid, cfg.loss.height_sigma_bins, h_cam, cam,
                                cfg.loss.height_span_m)


def geometry_terms(pred, batch, ctx: MatchContext, T_gt: SE2, cfg) -> dict[str, torch.Tensor]:
    out: dict[str, torch.Tensor] = {}
    present = [k in pred for k in RADIAL_KEYS]
    if any(present) and not all(present):
        missing = [k for k, p in zip(RADIAL_KEYS, present) if not p]
        raise ValueError(f"pred has a partial radial head: missing {missing} (need all of {RADIAL_KEYS})")
    if all(present):
        depth = require(batch, "tgt_grd_depth", "batch")
        valid = require(batch, "tgt_grd_depth_valid", "batch")
        out.update(ground_depth_losses(pred, depth, valid, cfg.model.radial_max_m, cfg.loss.depth_target))
    valid_grd = ctx.valid_grd.reshape(-1, ctx.grid.n, ctx.grid.n)
    height = require(batch, "tgt_sat_height", "batch")
    # GS-ViewBridge: satellite height supervision acts on the vertical head v (B.6.2)
    hw = pred["height_weights"] if "height_weights" in pred else require(pred, "weights", "pred")
    out["height"] = height_loss(
        hw, height, valid_grd, T_gt, ctx.grid, ctx.canvas, ctx.n_sat,
        cfg.loss.height_sigma_bins, cfg.loss.height_eps, _height_target(batch, height, ctx, T_gt, cfg),
    )
    out["geom"] = sum(out.values())
    return out


def semantic_terms(pred, ctx: MatchContext, lifted: _Lifted, T_gt: SE2) -> dict[str, torch.Tensor]:
    n, b = ctx.grid.n, ctx.logits.shape[0]
    vg = ctx.valid_grd.reshape(b, n, n)
    vs = ctx.valid_sat.reshape(b, ctx.n_sat, ctx.n_sat)
    logit_g = require(pred, "sem_logits_grd", "pred")
    logit_s = require(pred, "sem_logits_sat", "pred")
    ce_g = macro_soft_ce(logit_g, lifted.Y, vg & (lifted.vis > 0))
    ce_s = macro_soft_ce(logit_s, lifted.Y_sat, vs)
    fields = torch.cat([torch.softmax(logit_g, 1), vg[:, None].float()], dim=1)
    warped, inside = warp_grd_to_sat(fields, T_gt, ctx.grid, ctx.canvas, ctx.n_sat)
    overlap = inside & vs & (warped[:, -1] > 1.0 - 1e-3)
    js = js_divergence(warped[:, :-1], torch.softmax(logit_s, 1), overlap)
    return {"ce_grd": ce_g, "ce_sat": ce_s, "js": js, "semantic": 0.5 * (ce_g + ce_s) + js}


def hard_negative_term(ctx: MatchContext, lifted: _Lifted, T_gt: SE2, cfg) -> torch.Tensor:
    thr, k, rad = cfg.loss.hn_min_confidence, cfg.loss.hn_topk, cfg.loss.hn_radius_cells
    vg, vs = ctx.valid_grd, ctx.valid_sat
    cls_g, conf_g = semantic_class(lifted.Y)
    cls_s, conf_s = semantic_class(lifted.Y_sat)
    vis_g = lifted.vis.flatten(1)
    seen_g = vg & (vis_g > 0)
    pos_s = ctx.canvas.metres_to_cell(T_gt.apply(ctx.xy_grd), ctx.n_sat)  # ground anchors in the sat grid
    g2s = directional_hn(ctx.logits.transpose(1, 2), pos_s, ctx.n_sat, vs, seen_g & (conf_g >= thr),
                         vis_g * conf_g, cls_g, cls_s, vs & (conf_s >= thr), k, rad)
    pos_g = ctx.grid.metres_to_cell(T_gt.inverse().apply(ctx.xy_sat))  # sat anchors in the ground grid
    idx, w, _ = bilinear_neighbours(pos_g, ctx.grid.n)
    vis_at = (gather_cells(vis_g, idx) * w).sum(-1)  # the ground visibility warped to the anchor
    s2g = directional_hn(ctx.logits, pos_g, ctx.grid.n, vg, vs & (conf_s >= thr), vis_at * conf_s,
                         cls_s, cls_g, seen_g & (conf_g >= thr), k, rad)
    return 0.5 * (g2s + s2g)


def objective(pred, batch, cfg, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
    """Every loss term (FP32 scalars) and ``total``; see the module docstring."""
    device = require(pred, "desc_grd", "pred").device
    with torch.autocast(device.type, enabled=False):
        pred = _float_pred(pred)
        ctx = match_context(pred, batch, cfg)
        T_gt = SE2.from_yaw_t(require(batch, "gt_yaw_deg", "batch"), require(batch, "gt_xy_m", "batch"))
        T_gt = T_gt.to(device)
        if generator is None and "_draw_seed" in batch:
            generator = sample_generators(batch["_draw_seed"], device)
        out = base_terms(ctx, T_gt, cfg, generator)
        total = out["base"]
        if cfg.loss.geometry:
            out.update(geometry_terms(pred, batch, ctx, T_gt, cfg))
            total = total + cfg.loss.lambda_g * out["geom"]
        lifted = _Lifted(batch, ctx) if (cfg.loss.semantic or cfg.loss.hard_negative) else None
        if cfg.loss.semantic:
            out.update(semantic_terms(pred, ctx, lifted, T_gt))
            total = total + cfg.loss.lambda_s * out["semantic"]
        if cfg.loss.hard_negative:
            out["hn"] = hard_negative_term(ctx, lifted, T_gt, cfg)
            total = total + cfg.loss.lambda_h * out["hn"]
        out["total"] = total
    return out
