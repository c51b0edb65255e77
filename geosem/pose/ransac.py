"""Fixed-shape, vectorised RANSAC over SE(2), FG^2's evaluation protocol as defaults.

FG^2 (``utils/utils.py``, ``e2eProbabilisticProcrustesSolver``), per round: ``matches``
correspondences are drawn without replacement with probability ``P``; ``hypotheses`` minimal
sets of 3 distinct drawn matches are drawn without replacement with probability their ``P``
weight (``torch.multinomial(weights, 3)``) and solved by unweighted Procrustes; each hypothesis
is scored on all drawn matches by the soft inlier count ``sum sigmoid((5 / th) (th - residual))``.
The best hypothesis over all rounds is refined up to ``refine_iters`` times by Procrustes on the
hard inliers (residual <= ``refine_threshold_m``, unit weights) of the matches of its round, a
pass being taken only while the inlier count is >= 3 and grows.

Here all rounds are drawn at once (:func:`geosem.pose.sampling.draw_rounds`, ``head_tail``: an
exact equivalent of the draw that touches a few thousand entries per round instead of 2.8 M)
and scored together by one batched GEMM per chunk of rounds. Every shape is fixed
(``B x rounds x hypotheses x matches``); the only host sync is the sampler's check for a rare
redraw. A sample with no usable match gets the identity and ``ok = False`` without affecting
the others (FG^2 skips a hypothesis for the whole batch when one sample is rank-deficient).
Residuals are in metres. Named non-FG^2 options: ``minimal_sets="uniform"`` (triplets uniform
over the drawn matches) and ``refine="p_weighted"`` (``P``-weighted refinement on the hard
inliers, all passes), GeoSem's solver before the FG^2 protocol was matched.
"""

from __future__ import annotations

import torch

from geosem.geometry import SE2
from geosem.pose.procrustes import procrustes_rt
from geosem.pose.sampling import draw_rounds

_RAW = 2**62  # raw integers of the minimal-set draws: uniform in [0, 2^62), reduced by a modulo


def triplet_randoms(b: int, h: int, generator=None, device=None) -> torch.Tensor:
    """``[b, h, 3]`` raw integers in ``[0, 2^62)`` for :func:`weighted_triplets` /
    :func:`distinct_triplets`; ``generator``: one, or one per row (a list of ``b``)."""
    from geosem.matching import randint

    return randint(_RAW, (b, h, 3), generator, device)


def distinct_triplets(
    b: int, h: int, m: int, generator: torch.Generator | None = None, device=None,
    raw: torch.Tensor | None = None,
) -> torch.Tensor:
    """``[b, h, 3]`` indices in ``[0, m)``, three distinct values per row (uniform; modulo bias
    below ``2^-40``). ``raw``: the :func:`triplet_randoms` to use (else drawn from ``generator``)."""
    if m < 3:
        raise ValueError(f"RANSAC needs at least 3 matches per round, got {m}")
    raw = triplet_randoms(b, h, generator, device) if raw is None else raw
    i = raw[..., 0] % m
    j = raw[..., 1] % (m - 1)
    j = j + (j >= i).long()
    lo, hi = torch.minimum(i, j), torch.maximum(i, j)
    k = raw[..., 2] % (m - 2)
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
    return torch.bmm(coef, feats).clamp_min_(0.0)


def _gather_points(xy: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``xy [B, N, 2]`` at ``idx [B, ...]`` -> ``[B, ..., 2]``."""
    b = xy.shape[0]
    flat = idx.reshape(b, -1)
    out = xy.gather(1, flat[..., None].expand(-1, -1, 2))
    return out.reshape(*idx.shape, 2)


MINIMAL_SETS = ("weighted", "uniform")
REFINES = ("inliers", "p_weighted")


def weighted_triplets(w: torch.Tensor, h: int, generator=None,
                      raw: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """``[B, h, 3]`` indices drawn without replacement with probability ``w [B, m]``, and ``ok [B, h]``.

    ``torch.multinomial(w, 3)`` per row, fixed-shape: the weights are quantised to ``2^-40`` of
    their sum (an integer cumulative sum); each draw is uniform over the remaining integer mass
    (a raw integer of ``[0, 2^62)`` modulo it: bias below ``2^-22``) and mapped past the
    intervals of the entries already drawn. ``ok`` is False where fewer than 3 weights are
    positive. ``raw``: the :func:`triplet_randoms` to use (else drawn from ``generator``).
    """
    b, m = w.shape
    raw = triplet_randoms(b, h, generator, w.device) if raw is None else raw
    scale = (2.0**40) / w.sum(1, keepdim=True).clamp_min(1e-30)
    q = (w.clamp_min(0) * scale).long()
    cdf = q.cumsum(1)
    total = cdf[:, -1:].expand(b, h)
    picked, lo_q = [], []  # (interval start, width) of the drawn entries, in draw order
    removed = torch.zeros(b, h, dtype=torch.long, device=w.device)
    for n in range(3):
        r = raw[..., n] % (total - removed).clamp_min(1)
        for lo, width in sorted_intervals(lo_q):
            r = r + width * (r >= lo).long()
        j = torch.searchsorted(cdf, r, right=True).clamp_max(m - 1)
        qj = q.gather(1, j)
        picked.append(j)
        lo_q.append((cdf.gather(1, j) - qj, qj))
        removed = removed + qj
    ok = (q > 0).sum(1, keepdim=True).expand(b, h) >= 3
    return torch.stack(picked, -1), ok


def sorted_intervals(lo_q: list) -> list:
    """Disjoint intervals ``(lo [B, h], width [B, h])`` sorted by ``lo`` elementwise (at most 2)."""
    if len(lo_q) < 2:
        return lo_q
    (l0, w0), (l1, w1) = lo_q
    swap = l1 < l0
    return [(torch.where(swap, l1, l0), torch.where(swap, w1, w0)),
            (torch.where(swap, l0, l1), torch.where(swap, w0, w1))]


def _hypotheses(g, s, w, hypotheses: int, minimal_sets: str, raw):
    """``R [B, H, 2, 2]``, ``t [B, H, 2]``, ``ok [B, H]``: minimal sets of ``g, s [B, m, 2]``
    from the raw integers ``raw [B, H, 3]`` (:func:`triplet_randoms`)."""
    b, m, _ = g.shape
    if minimal_sets == "weighted":
        tri, ok_draw = weighted_triplets(w, hypotheses, raw=raw)
    else:
        tri = distinct_triplets(b, hypotheses, m, raw=raw)
        ok_draw = ((w > 0).gather(1, tri.reshape(b, -1)).reshape(tri.shape)).all(-1)
    ones = torch.ones_like(tri, dtype=g.dtype)
    R, t, ok = procrustes_rt(_gather_points(g, tri), _gather_points(s, tri), ones)
    return R, t, ok & ok_draw


def _best_of_rounds(g, s, w, hypotheses, threshold_m, minimal_sets, raw):
    """Best hypothesis of each row of ``g, s [N, m, 2]``: ``R [N, 2, 2]``, ``t [N, 2]``, ``score [N]``."""
    R, t, ok = _hypotheses(g, s, w, hypotheses, minimal_sets, raw)
    beta = 5.0 / threshold_m  # soft inlier: sigmoid(beta (th - r)), in place on the [N, H, m] block
    soft = squared_residuals_gemm(R, t, g, s).sqrt_().mul_(-beta).add_(beta * threshold_m).sigmoid_()
    live = (w > 0).to(g.dtype)
    score = torch.bmm(soft, live[:, :, None])[..., 0]
    score = torch.where(ok, score, torch.full_like(score, -1.0))
    best, h = score.max(dim=1)
    R_best = R.gather(1, h[:, None, None, None].expand(-1, 1, 2, 2))[:, 0]
    t_best = t.gather(1, h[:, None, None].expand(-1, 1, 2))[:, 0]
    return R_best, t_best, best


def refine(R, t, g, s, w, iters: int, threshold_m: float, mode: str = "inliers"):
    """Procrustes on the hard inliers of ``g, s [B, m, 2]``, ``iters`` passes.

    ``inliers`` (FG^2): unit weights, a pass is taken while the inlier count is >= 3 and grows.
    ``p_weighted``: ``w``-weighted, every pass. Degenerate passes keep ``R, t``.
    """
    count_pre = torch.full(w.shape[:1], 3.0, device=w.device)
    for _ in range(iters):
        res = residuals(R[:, None], t[:, None], g, s)[:, 0]
        inl = ((res <= threshold_m) & (w > 0)).to(w.dtype)
        if mode == "inliers":
            count = inl.sum(-1)
            go = (count >= 3) & (count > count_pre)
            count_pre = torch.where(go, count, count_pre)
            R2, t2, ok = procrustes_rt(g, s, inl)
            ok = ok & go
        else:
            R2, t2, ok = procrustes_rt(g, s, w * inl)
        R = torch.where(ok[:, None, None], R2, R)
        t = torch.where(ok[:, None], t2, t)
    return R, t


def _check(minimal_sets: str, refine_mode: str) -> None:
    if minimal_sets not in MINIMAL_SETS:
        raise ValueError(f"unknown ransac minimal_sets {minimal_sets!r}; known: {', '.join(MINIMAL_SETS)}")
    if refine_mode not in REFINES:
        raise ValueError(f"unknown ransac refine {refine_mode!r}; known: {', '.join(REFINES)}")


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
    sampler: str = "head_tail",
    minimal_sets: str = "weighted",
    refine_mode: str = "inliers",
    chunk_elems: int = 0,
) -> tuple[SE2, torch.Tensor]:
    """RANSAC ``T_sat_from_grd`` from ``P [B, Ns, Ng]``, ``xy_sat [B, Ns, 2]``, ``xy_grd [B, Ng, 2]``.

    ``chunk_elems``: rounds are scored together in chunks of at most this many residuals
    (``B x rounds x hypotheses x matches``); 0: 2^26 (256 MiB of float32) on an accelerator,
    2^20 on the CPU, where one round's block staying in cache is twice as fast. Returns the
    :class:`SE2` batch and ``ok [B]`` (False: no valid hypothesis; identity). ``generator``: one
    generator, or one per sample (a list of ``B``): then every draw of sample ``i`` (its rounds'
    matches, its minimal sets) comes from ``generator[i]`` alone, and its pose does not depend on
    the batch it is solved in (:func:`geosem.matching.per_sample`).
    """
    _check(minimal_sets, refine_mode)
    b, ns, ng = P.shape
    P = P.float()
    matches = min(matches, ns * ng)
    idx = draw_rounds(P, matches, rounds, generator, sampler)  # [B, R, m]
    # every round's minimal-set randoms up front, per sample: the chunks below mix samples
    raw = triplet_randoms(b, rounds * hypotheses, generator, P.device).reshape(b * rounds, hypotheses, 3)
    flat = idx.reshape(b, -1)
    w = P.reshape(b, -1).gather(1, flat).reshape(b * rounds, matches)
    g = _gather_points(xy_grd, flat % ng).reshape(b * rounds, matches, 2)
    s = _gather_points(xy_sat, flat // ng).reshape(b * rounds, matches, 2)
    chunk_elems = chunk_elems or (2**20 if P.device.type == "cpu" else 2**26)
    step = max(1, chunk_elems // max(1, hypotheses * matches))
    parts = [_best_of_rounds(g[i:i + step], s[i:i + step], w[i:i + step], hypotheses, threshold_m,
                             minimal_sets, raw[i:i + step]) for i in range(0, b * rounds, step)]
    R, t, score = (torch.cat(x).reshape(b, rounds, *x[0].shape[1:]) for x in zip(*parts))
    best, r = score.max(dim=1)
    R = R.gather(1, r[:, None, None, None].expand(-1, 1, 2, 2))[:, 0]
    t = t.gather(1, r[:, None, None].expand(-1, 1, 2))[:, 0]
    pick = (torch.arange(b, device=P.device) * rounds + r)
    R, t = refine(R, t, g[pick], s[pick], w[pick], refine_iters, refine_threshold_m, refine_mode)
    ok = best > 0
    eye = SE2.identity(b, device=P.device)
    R = torch.where(ok[:, None, None], R, eye.R)
    t = torch.where(ok[:, None], t, eye.t)
    return SE2(R, t), ok
