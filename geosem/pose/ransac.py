"""Fixed-shape, vectorised RANSAC over SE(2) (FG^2's evaluation protocol as defaults).

Per round: ``matches`` correspondences are drawn without replacement from ``P`` (Gumbel-top-k,
weights = their ``P`` values), ``hypotheses`` minimal sets of 3 *distinct* drawn matches are
solved by Procrustes (unit weights), each hypothesis is scored on all drawn matches by the
soft inlier count ``sum sigmoid((5 / th) (th - residual))``. The best hypothesis over all
rounds is refined ``refine_iters`` times by weighted Procrustes (``P`` weights) on the hard
inliers (residual < ``refine_threshold_m``) of the matches of its round; a refinement that is
degenerate keeps the previous estimate (a refinement whose inlier set did not change returns
the same pose, so running all passes equals FG^2's early stop).

Every shape is fixed (``B x hypotheses x matches``), there is no ``.item()`` and no
data-dependent indexing; a sample with no usable match gets the identity and ``ok = False``
without affecting the others. Residuals are in metres.
"""

from __future__ import annotations

import torch

from geosem.geometry import SE2
from geosem.matching import inverse_prob, sample_correspondences
from geosem.pose.procrustes import procrustes_rt


def distinct_triplets(
    b: int, h: int, m: int, generator: torch.Generator | None = None, device=None
) -> torch.Tensor:
    """``[b, h, 3]`` indices in ``[0, m)``, three distinct values per row (uniform)."""
    if m < 3:
        raise ValueError(f"RANSAC needs at least 3 matches per round, got {m}")
    kw = dict(generator=generator, device=device)
    i = torch.randint(0, m, (b, h), **kw)
    j = torch.randint(0, m - 1, (b, h), **kw)
    j = j + (j >= i).long()
    lo, hi = torch.minimum(i, j), torch.maximum(i, j)
    k = torch.randint(0, m - 2, (b, h), **kw)
    k = k + (k >= lo).long()
    k = k + (k >= hi).long()
    return torch.stack([i, j, k], dim=-1)


def residuals(R: torch.Tensor, t: torch.Tensor, g: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """``||s - (R g + t)||`` for ``R [B, H, 2, 2]``, ``t [B, H, 2]``, ``g, s [B, M, 2]`` -> ``[B, H, M]``."""
    gx, gy = g[:, None, :, 0], g[:, None, :, 1]
    dx = s[:, None, :, 0] - (R[..., 0, 0, None] * gx + R[..., 0, 1, None] * gy + t[..., 0, None])
    dy = s[:, None, :, 1] - (R[..., 1, 0, None] * gx + R[..., 1, 1, None] * gy + t[..., 1, None])
    return torch.sqrt(dx * dx + dy * dy)


def squared_residuals_gemm(
    R: torch.Tensor, t: torch.Tensor, g: torch.Tensor, s: torch.Tensor
) -> torch.Tensor:
    """``||s - (R g + t)||^2`` as one batched matrix product: ``[B, H, M]``.

    With ``R = [[c, n], [-n, c]]`` and ``u = R^T t``: ``|s|^2 + |g|^2 + |t|^2 - 2 c A - 2 n B
    - 2 t.s + 2 u.g``, where ``A = s.g`` and ``B = s_x g_y - s_y g_x`` depend on the match only.
    Rounding error is about ``1e-7 (|s|^2 + |g|^2)`` (~1e-3 m^2 at 70 m), fine for scoring.
    """
    sx, sy, gx, gy = s[..., 0], s[..., 1], g[..., 0], g[..., 1]
    feats = torch.stack([sx * sx + sy * sy + gx * gx + gy * gy, torch.ones_like(sx), sx * gx + sy * gy,
                         sx * gy - sy * gx, sx, sy, gx, gy], dim=1)  # [B, 8, M]
    c, n = R[..., 0, 0], R[..., 0, 1]
    u = torch.einsum("bhji,bhj->bhi", R, t)
    coef = torch.stack([torch.ones_like(c), (t * t).sum(-1), -2 * c, -2 * n, -2 * t[..., 0], -2 * t[..., 1],
                        2 * u[..., 0], 2 * u[..., 1]], dim=-1)  # [B, H, 8]
    return torch.bmm(coef, feats).clamp_min(0.0)


def _gather_points(xy: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``xy [B, N, 2]`` at ``idx [B, ...]`` -> ``[B, ..., 2]``."""
    b = xy.shape[0]
    flat = idx.reshape(b, -1)
    out = xy.gather(1, flat[..., None].expand(-1, -1, 2))
    return out.reshape(*idx.shape, 2)


def _round_hypotheses(g, s, w, hypotheses, threshold_m, generator):
    """Best hypothesis of one round: ``R [B, 2, 2]``, ``t [B, 2]``, ``score [B]``."""
    b, m, _ = g.shape
    live = (w > 0).float()
    tri = distinct_triplets(b, hypotheses, m, generator, g.device)
    ones = torch.ones_like(tri, dtype=g.dtype)
    R, t, ok = procrustes_rt(_gather_points(g, tri), _gather_points(s, tri), ones)
    ok = ok & (live.gather(1, tri.reshape(b, -1)).reshape(tri.shape) > 0).all(-1)
    res = torch.sqrt(squared_residuals_gemm(R, t, g, s))
    score = torch.bmm(torch.sigmoid((5.0 / threshold_m) * (threshold_m - res)), live[:, :, None])[..., 0]
    score = torch.where(ok, score, torch.full_like(score, -1.0))
    best, h = score.max(dim=1)
    R_best = R.gather(1, h[:, None, None, None].expand(-1, 1, 2, 2))[:, 0]
    t_best = t.gather(1, h[:, None, None].expand(-1, 1, 2))[:, 0]
    return R_best, t_best, best


def refine(R, t, g, s, w, iters: int, threshold_m: float):
    """Weighted Procrustes on hard inliers, ``iters`` passes; degenerate passes keep ``R, t``."""
    for _ in range(iters):
        res = residuals(R[:, None], t[:, None], g, s)[:, 0]
        inl = (res < threshold_m) & (w > 0)
        R2, t2, ok = procrustes_rt(g, s, w * inl)
        R = torch.where(ok[:, None, None], R2, R)
        t = torch.where(ok[:, None], t2, t)
    return R, t


@torch.no_grad()
def ransac_pose(
    P: torch.Tensor,
    xy_sat: torch.Tensor,
    xy_grd: torch.Tensor,
    rounds: int = 20,
    matches: int = 8192,
    hypotheses: int = 100,
    threshold_m: float = 5.0,
    refine_iters: int = 4,
    refine_threshold_m: float = 2.5,
    generator: torch.Generator | None = None,
) -> tuple[SE2, torch.Tensor]:
    """RANSAC ``T_sat_from_grd`` from ``P [B, Ns, Ng]``, ``xy_sat [B, Ns, 2]``, ``xy_grd [B, Ng, 2]``.

    Returns the :class:`SE2` batch and ``ok [B]`` (False: no valid hypothesis; identity).
    """
    b, ns, ng = P.shape
    P = P.float()
    matches = min(matches, ns * ng)
    best_score = torch.full((b,), -1.0, device=P.device)
    best = SE2.identity(b, device=P.device)
    R, t = best.R, best.t
    keep_g = torch.zeros(b, matches, 2, device=P.device)
    keep_s, keep_w = torch.zeros_like(keep_g), torch.zeros(b, matches, device=P.device)
    inv_P = inverse_prob(P.reshape(b, ns * ng))
    for _ in range(rounds):
        idx_s, idx_g, w = sample_correspondences(P, matches, generator, inv_P)
        g, s = _gather_points(xy_grd, idx_g), _gather_points(xy_sat, idx_s)
        R_r, t_r, score = _round_hypotheses(g, s, w, hypotheses, threshold_m, generator)
        up = score > best_score
        R = torch.where(up[:, None, None], R_r, R)
        t = torch.where(up[:, None], t_r, t)
        keep_g = torch.where(up[:, None, None], g, keep_g)
        keep_s = torch.where(up[:, None, None], s, keep_s)
        keep_w = torch.where(up[:, None], w, keep_w)
        best_score = torch.where(up, score, best_score)
    R, t = refine(R, t, keep_g, keep_s, keep_w, refine_iters, refine_threshold_m)
    ok = best_score > 0
    eye = SE2.identity(b, device=P.device)
    R = torch.where(ok[:, None, None], R, eye.R)
    t = torch.where(ok[:, None], t, eye.t)
    return SE2(R, t), ok
