"""FG^2 base objective: ``L_base = VCE + beta * InfoNCE`` (reference.md section 4).

- VCE: mean over a ``k x k`` grid of virtual points on ``[-e, e]^2`` m of the distance between
  their images under the true and the estimated pose, averaged over the samples whose solve is
  valid (``ok``). ``frame`` (``loss.vce_frame``) places the points:

  - ``tile_centre`` (FG^2's loss, the paper's default): points ``y`` around the **tile centre**
    in the satellite frame, mapped satellite -> ground, ``||T_gt^-1(y) - T_hat^-1(y)||``. A yaw
    error ``d`` costs ``2 sin(d/2) |y - t|``: it is weighted by the camera's distance from the
    tile centre (the lever arm), as in FG^2 (5 deg: 0.19 / 0.88 / 1.75 m at 0 / 10 / 20 m);
  - ``camera`` (non-paper): points ``x`` around the **camera** in the ground frame, mapped
    ground -> satellite, ``||T_gt(x) - T_hat(x)||``; a yaw error is weighted by ``|x|`` <= 2.5
    m only (5 deg: 0.19 m wherever the camera is).

  A translation-only error ``delta`` costs ``|delta|`` in both.
- InfoNCE, both directions, on the raw matching logits. The anchors are the distinct cells
  drawn by the correspondence sampler (padding draws of zero weight excluded); the positive of
  an anchor is the cell nearest to its image under the ground-truth pose, found with the TRUE
  cell geometry (ground cells: ``BEVGrid``, pitch 71/40 m; satellite cells: the canvas at the
  sample's metres per pixel). Anchors whose positive is outside the other grid, or on an
  invalid cell, are excluded. Each direction is a mean over anchors per sample, then over the
  samples that have anchors; the two directions are averaged (as FG^2 does).

Both means over samples are over the *global* batch (:mod:`geosem.losses.reduce`).
"""

from __future__ import annotations

import torch

from geosem.geometry import SE2, BEVGrid, SatelliteCanvas
from geosem.losses.config import VCE_FRAMES  # the names live in the typed config
from geosem.losses.reduce import pooled_ratio
from geosem.matching import NEG


def virtual_points(k: int = 10, extent_m: float = 2.5, device=None) -> torch.Tensor:
    """``[k * k, 2]`` points on a regular grid over ``[-extent, extent]^2`` (m, the frame is the caller's)."""
    a = torch.linspace(-extent_m, extent_m, k, device=device)
    return torch.stack(torch.meshgrid(a, a, indexing="ij"), dim=-1).reshape(-1, 2)


def vce_per_sample(T_hat: SE2, T_gt: SE2, k: int = 10, extent_m: float = 2.5,
                   frame: str = "tile_centre") -> torch.Tensor:
    """``[B]`` virtual correspondence error of each sample (module docstring, ``frame``)."""
    if frame == "tile_centre":  # points around the tile centre, satellite -> ground
        A, B = T_gt.inverse(), T_hat.inverse()
    elif frame == "camera":  # points around the camera, ground -> satellite
        A, B = T_gt, T_hat
    else:
        raise ValueError(f"loss.vce_frame={frame!r}; expected one of {', '.join(VCE_FRAMES)}")
    x = virtual_points(k, extent_m, T_gt.t.device)[None].expand(len(T_gt), -1, -1)
    return (A.apply(x) - B.apply(x)).norm(dim=-1).mean(-1)


def vce_loss(T_hat: SE2, T_gt: SE2, ok: torch.Tensor, k: int = 10, extent_m: float = 2.5,
             frame: str = "tile_centre") -> torch.Tensor:
    """Virtual correspondence error, mean over valid samples (0 when none is valid)."""
    err = vce_per_sample(T_hat, T_gt, k, extent_m, frame)
    return pooled_ratio(torch.where(ok, err, torch.zeros_like(err)).sum(), ok.sum())


def drawn_cells(idx: torch.Tensor, weight: torch.Tensor, n_cells: int) -> torch.Tensor:
    """``[B, n_cells]`` bool: cells drawn at least once with a non-zero weight."""
    hits = torch.zeros(idx.shape[0], n_cells, device=idx.device)
    return hits.scatter_add_(1, idx, (weight > 0).float()) > 0


def flat_cell(rc: torch.Tensor, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Nearest flat cell of continuous ``(row, col)`` ``[B, A, 2]`` and whether it is inside."""
    r = torch.round(rc)
    inside = ((r >= 0) & (r <= n - 1)).all(-1)
    r = r.clamp(0, n - 1).long()
    return r[..., 0] * n + r[..., 1], inside


def positives_grd_to_sat(xy_grd, T_gt: SE2, canvas: SatelliteCanvas, n_sat: int):
    """Satellite cell of each ground cell under ``T_gt``: flat ``[B, Ng]`` and inside ``[B, Ng]``."""
    return flat_cell(canvas.metres_to_cell(T_gt.apply(xy_grd), n_sat), n_sat)


def positives_sat_to_grd(xy_sat, T_gt: SE2, grid: BEVGrid):
    """Ground cell of each satellite cell under ``T_gt``: flat ``[B, Ns]`` and inside ``[B, Ns]``."""
    return flat_cell(grid.metres_to_cell(T_gt.inverse().apply(xy_sat)), grid.n)


def _directional_mean(nll: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    per = torch.where(mask, nll, torch.zeros_like(nll)).sum(-1) / mask.sum(-1).clamp_min(1)
    has = mask.any(-1)
    return pooled_ratio(per.sum(), has.sum())


def infonce_loss(ctx, T_gt: SE2, idx_s, idx_g, weight) -> torch.Tensor:
    """Symmetric InfoNCE on ``ctx.logits`` (a :class:`geosem.pose.predict.MatchContext`)."""
    logits, vs, vg = ctx.logits, ctx.valid_sat, ctx.valid_grd
    b, ns, ng = logits.shape
    # satellite anchors -> ground positives (softmax over the valid ground cells of each row)
    j_g, in_g = positives_sat_to_grd(ctx.xy_sat, T_gt, ctx.grid)
    logp = torch.log_softmax(torch.where(vg[:, None, :], logits, torch.full_like(logits, NEG)), dim=2)
    nll_s = -logp.gather(2, j_g[..., None])[..., 0]  # [B, Ns]
    m_s = drawn_cells(idx_s, weight, ns) & vs & in_g & vg.gather(1, j_g)
    # ground anchors -> satellite positives (softmax over the valid satellite cells of each column)
    j_s, in_s = positives_grd_to_sat(ctx.xy_grd, T_gt, ctx.canvas, ctx.n_sat)
    logp = torch.log_softmax(torch.where(vs[:, :, None], logits, torch.full_like(logits, NEG)), dim=1)
    nll_g = -logp.gather(1, j_s[:, None, :])[:, 0]  # [B, Ng]
    m_g = drawn_cells(idx_g, weight, ng) & vg & in_s & vs.gather(1, j_s)
    return 0.5 * (_directional_mean(nll_s, m_s) + _directional_mean(nll_g, m_g))
