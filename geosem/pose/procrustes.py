"""Closed-form weighted 2-D Procrustes (paper eq. procrustes), FP32, no SVD / det.

For correspondences ``g_n`` (ground frame) and ``s_n`` (satellite frame) with weights
``c_n >= 0`` the minimiser of ``sum_n c_n ||s_n - R g_n - t||^2`` over SE(2) is found from the
weighted centroids ``g_bar, s_bar`` and the centred points ``g', s'``. With our compass-yaw
rotation ``R(yaw) = [[cos, sin], [-sin, cos]]``,

    sum_n c_n s'_n^T R g'_n = cos(yaw) a + sin(yaw) b,
    a = sum_n c_n (s'_x g'_x + s'_y g'_y),   b = sum_n c_n (s'_x g'_y - s'_y g'_x),

so ``yaw = atan2(b, a)``, i.e. ``(cos, sin) = (a, b) / hypot(a, b)`` (used directly, which keeps
``R`` exactly orthonormal and is smooth across yaw = +-180), and ``t = s_bar - R g_bar``.

``cov`` (optional, DenseFlow's least squares): weights of the rotation terms ``a, b`` apart from
the centroid weights ``c``; DenseFlow's code centres with ``c`` and multiplies both centred point
sets by ``c`` before forming the cross-covariance, i.e. ``cov = c^2``. ``t = s_bar - R g_bar``
is then no longer the minimiser of one weighted sum, but exactly what that code computes.

Validity per sample: total weight ``W > eps`` and ``hypot(a, b) / W > min_spread`` (m^2; zero
when all points coincide, where the rotation is undefined; collinear points are fine). Invalid
samples get the identity and ``ok = False``; every division uses a safe denominator selected
with ``torch.where`` so they propagate no NaN / Inf gradients to the other samples.
"""

from __future__ import annotations

import torch

from geosem.geometry import SE2


def cross_covariance_terms(
    g: torch.Tensor, s: torch.Tensor, c: torch.Tensor, eps: float = 1e-10, cov: torch.Tensor | None = None
) -> tuple[torch.Tensor, ...]:
    """Weighted centroids and rotation terms: ``g_bar [..., 2]``, ``s_bar [..., 2]``, ``a, b, W [...]``.

    ``g``, ``s``: ``[..., N, 2]``; ``c``: ``[..., N]``; ``cov`` (``[..., N]``, default ``c``): the
    weights of ``a, b``. ``W`` is the total weight ``sum c``.
    """
    w_tot = c.sum(-1)
    w_safe = torch.where(w_tot > eps, w_tot, torch.ones_like(w_tot))
    gx, gy, sx, sy = g[..., 0], g[..., 1], s[..., 0], s[..., 1]  # per component: [..., N] ops only
    gbx, gby = (c * gx).sum(-1) / w_safe, (c * gy).sum(-1) / w_safe
    sbx, sby = (c * sx).sum(-1) / w_safe, (c * sy).sum(-1) / w_safe
    gx, gy = gx - gbx[..., None], gy - gby[..., None]
    sx, sy = sx - sbx[..., None], sy - sby[..., None]
    cw = c if cov is None else cov
    a = (cw * (sx * gx + sy * gy)).sum(-1)
    b = (cw * (sx * gy - sy * gx)).sum(-1)
    return torch.stack([gbx, gby], -1), torch.stack([sbx, sby], -1), a, b, w_tot


def procrustes_rt(
    g: torch.Tensor, s: torch.Tensor, c: torch.Tensor, eps: float = 1e-10, min_spread: float = 1e-6,
    cov: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Batched solver over any leading dims: ``R [..., 2, 2]``, ``t [..., 2]``, ``ok [...]``."""
    g_bar, s_bar, a, b, w_tot = cross_covariance_terms(g, s, c, eps, cov)
    r2 = a * a + b * b
    w_cov = w_tot if cov is None else cov.sum(-1)  # the spread test in the units of a, b
    w_safe = torch.where(w_cov > eps, w_cov, torch.ones_like(w_cov))
    ok = (w_tot > eps) & (w_cov > eps) & (r2 > (min_spread * w_safe) ** 2)
    r = torch.sqrt(torch.where(ok, r2, torch.ones_like(r2)))
    cos = torch.where(ok, a, torch.ones_like(a)) / r
    sin = torch.where(ok, b, torch.zeros_like(b)) / r
    R = torch.stack([torch.stack([cos, sin], -1), torch.stack([-sin, cos], -1)], -2)
    t = s_bar - torch.einsum("...ij,...j->...i", R, g_bar)
    t = torch.where(ok[..., None], t, torch.zeros_like(t))
    return R, t, ok


def weighted_procrustes(
    g: torch.Tensor, s: torch.Tensor, c: torch.Tensor, eps: float = 1e-10, min_spread: float = 1e-6,
    cov: torch.Tensor | None = None,
) -> tuple[SE2, torch.Tensor]:
    """``T_sat_from_grd`` minimising ``sum c ||s - T(g)||^2``: ``g, s [B, N, 2]``, ``c [B, N]``
    (``cov [B, N]``: other weights of the rotation terms, module docstring).

    Returns the :class:`SE2` batch and ``ok [B]`` (invalid samples: identity).
    """
    if g.shape != s.shape or g.dim() != 3 or g.shape[-1] != 2 or c.shape != g.shape[:2]:
        raise ValueError(
            f"weighted_procrustes: expected g, s [B, N, 2] and c [B, N]; got g {tuple(g.shape)}, "
            f"s {tuple(s.shape)}, c {tuple(c.shape)}"
        )
    if cov is not None and cov.shape != c.shape:
        raise ValueError(f"weighted_procrustes: cov must have c's shape {tuple(c.shape)}, "
                         f"got {tuple(cov.shape)}")
    R, t, ok = procrustes_rt(g.float(), s.float(), c.float(), eps, min_spread,
                             None if cov is None else cov.float())
    return SE2(R, t), ok
