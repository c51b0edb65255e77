"""Geometry supervision (paper eq. geometry-loss, Appendix B.3): L_geom = surface + radial-dist +
depth + uncertainty + height.

Ground targets are per-pixel radial distances ``tgt_grd_depth [B, Hg, Wg]`` (m) with
``tgt_grd_depth_valid``. They are brought to the radial head's feature map ``h x w`` by
**min-pooling**: each feature cell takes the smallest valid distance among its pixels (the
nearest surface, which never invents a distance between a foreground and a background surface
as averaging would) and is valid when at least half of its pixels are valid.
``in_range`` = valid and ``0 < d <= radial_max_m``.

- surface: BCE of ``surface_logit`` against ``in_range`` over every feature cell;
- radial-dist: cross-entropy of the ``R``-bin distribution (centres ``linspace(0, max, R)``,
  see :func:`radial_bin_centres`) against a target that splits ``d`` linearly between its two
  neighbouring bin centres, over ``in_range`` cells;
- depth: L1 of ``depth_mean`` against ``d`` over ``in_range`` cells;
- uncertainty: **Laplace** NLL ``|d - mu| / sigma + log sigma`` with ``mu = depth_mean``
  detached and ``sigma = depth_std`` (clamped at 1e-3 m), over ``in_range`` cells — the Laplace
  form matches the L1 depth term and is robust to teacher outliers;
- height: exactly Appendix B.3 (:func:`height_target`, :func:`height_loss`).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from geosem.geometry import SE2, BEVGrid, SatelliteCanvas
from geosem.losses.bev_targets import sat_to_grid, warp_sat_to_grd

BIG_M = 1.0e6  # "no surface" distance used by the min-pooling


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``x`` over ``mask`` (0 when the mask is empty; masked entries may be non-finite)."""
    m = mask.bool()
    return torch.where(m, x, torch.zeros_like(x)).sum() / m.sum().clamp_min(1)


def radial_bin_centres(num_bins: int, max_m: float, device=None) -> torch.Tensor:
    """Radial bin centres ``d_b``: ``linspace(0, max_m, num_bins)`` (m)."""
    return torch.linspace(0.0, max_m, num_bins, device=device)


def depth_to_feature_map(depth: torch.Tensor, valid: torch.Tensor, size: tuple[int, int]):
    """Min-pool ``depth [B, Hg, Wg]`` to ``[B, h, w]``; returns ``(depth, valid)`` (see module)."""
    ok = valid.bool() & (depth > 0)
    d = torch.where(ok, depth.float(), torch.full_like(depth, BIG_M, dtype=torch.float32))
    d_min = -F.adaptive_max_pool2d(-d[:, None], size)[:, 0]
    frac = F.adaptive_avg_pool2d(ok.float()[:, None], size)[:, 0]
    return d_min, (frac >= 0.5) & (d_min < BIG_M)


def radial_soft_target(d: torch.Tensor, num_bins: int, max_m: float) -> torch.Tensor:
    """Linear split of ``d [...]`` between its two neighbouring bin centres: ``[..., R]``."""
    step = max_m / (num_bins - 1)
    pos = (d / step).clamp(0.0, num_bins - 1.0)
    lo = pos.floor().clamp(max=num_bins - 2)
    frac = (pos - lo)[..., None]
    lo = lo.long()[..., None]
    t = torch.zeros(*d.shape, num_bins, device=d.device)
    return t.scatter(-1, lo, 1.0 - frac).scatter(-1, lo + 1, frac)


def ground_depth_losses(pred, depth, valid, max_m: float) -> dict[str, torch.Tensor]:
    """``surface``, ``radial_dist``, ``depth``, ``uncertainty`` (module docstring)."""
    surface_logit = pred["surface_logit"].float()[:, 0]  # [B, h, w]
    d, ok = depth_to_feature_map(depth, valid, tuple(surface_logit.shape[-2:]))
    in_range = ok & (d <= max_m)
    surface = F.binary_cross_entropy_with_logits(surface_logit, in_range.float())
    logits = pred["radial_logits"].float()  # [B, R, h, w]
    target = radial_soft_target(d, logits.shape[1], max_m).permute(0, 3, 1, 2)
    ce = -(target * F.log_softmax(logits, dim=1)).sum(1)
    mu = pred["depth_mean"].float()[:, 0]
    sigma = pred["depth_std"].float()[:, 0].clamp_min(1e-3)
    nll = (d - mu.detach()).abs() / sigma + torch.log(sigma)
    return {
        "surface": surface,
        "radial_dist": masked_mean(ce, in_range),
        "depth": masked_mean((mu - d).abs(), in_range),
        "uncertainty": masked_mean(nll, in_range),
    }


def height_target(height: torch.Tensor, n: int, n_z: int, sigma_bins: float) -> torch.Tensor:
    """Gaussian soft height target on the satellite grid: ``[B, Hs, Ws]`` -> ``[B, n_z, n, n]``.

    Relative height ``h in [0, 1]``, bilinearly resized to ``n x n``, maps to the continuous bin
    index ``(n_z - 1) h``; the target is a Gaussian of ``sigma_bins`` over the ``n_z`` bins,
    normalised to sum 1.
    """
    h = sat_to_grid(height.float()[:, None], n, mode="bilinear").clamp(0.0, 1.0)
    k = torch.arange(n_z, device=h.device, dtype=torch.float32)[None, :, None, None]
    g = torch.exp(-0.5 * ((k - (n_z - 1) * h) / sigma_bins) ** 2)
    return g / g.sum(1, keepdim=True)


def height_loss(
    weights: torch.Tensor, height: torch.Tensor, valid_grd: torch.Tensor, T_gt: SE2,
    grid: BEVGrid, canvas: SatelliteCanvas, n_sat: int, sigma_bins: float = 0.75, eps: float = 1e-8,
) -> torch.Tensor:
    """Paper eq. height-loss: ``-1 / (|Omega| log n_z) sum_Omega sum_k h_hat log max(w, eps)``.

    ``weights [B, n, n, n_z]``: the aggregation weights ``w_ijk``; ``height [B, Hs, Ws]``;
    ``valid_grd [B, n, n]``. ``Omega``: valid ground cells whose centre lies on the tile.
    """
    n_z = weights.shape[-1]
    target = height_target(height, n_sat, n_z, sigma_bins)
    h_hat, inside = warp_sat_to_grd(target, T_gt, grid, canvas)  # [B, n_z, n, n]
    omega = inside & valid_grd.bool()
    logw = torch.log(weights.float().clamp_min(eps)).permute(0, 3, 1, 2)
    ce = -(h_hat * logw).sum(1)
    return masked_mean(ce, omega) / math.log(n_z)
