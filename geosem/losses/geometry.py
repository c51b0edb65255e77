"""Geometry supervision (paper eq. geometry-loss, Appendix B.3): L_geom = surface + radial-dist +
depth + uncertainty + height.

Ground targets are per-pixel radial distances ``tgt_grd_depth [B, Hg, Wg]`` (m) with
``tgt_grd_depth_valid``, at the image resolution (finer than the radial head's feature map
``h x w``). A pixel is *in range* when valid and ``0 < d <= radial_max_m``; each pixel belongs to
one feature cell (``floor(v h / Hg), floor(u w / Wg)``). The paper does not say how pixel depths
become per-cell targets; ``loss.depth_target`` picks one (registry :data:`DEPTH_TARGETS`):

- ``histogram`` (default; our choice, the paper is silent): the soft per-cell target. Every
  in-range pixel splits its distance linearly between its two neighbouring bin centres; the
  cell's target distribution is the mean of these over its in-range pixels (a histogram of the
  cell's depths over the ``R`` radial bins) and its surface target is the in-range *fraction* of
  its pixels, so the best reachable ``p_s p_r(b)`` is the share of the cell's pixels at distance
  ``d_b``.
  surface: BCE of ``surface_logit`` against the in-range fraction, over every cell;
  radial-dist: cross-entropy against the histogram, mean over cells with an in-range pixel,
  weighted by their in-range fraction; depth: L1 of ``depth_mean`` against the cell's mean
  in-range depth (the mean of the histogram); uncertainty: the Laplace NLL averaged over the
  cell's in-range pixels, ``E_p |d_p - mu| / sigma + log sigma`` (``mu`` detached), minimised at
  ``sigma`` = the cell's mean absolute deviation from ``mu``; both weighted like radial-dist.
- ``minpool_hat`` (the former default, kept for comparison): **min-pooling**: each cell takes the
  smallest in-range distance among its pixels (the nearest surface) and is valid when at least
  half of its pixels are valid; surface = BCE against that validity, radial-dist = cross-entropy
  against the two-bin hat of ``d``, depth = L1, uncertainty = Laplace NLL
  ``|d - mu| / sigma + log sigma``, over valid cells. At 8 x 16 features it places content worse
  under the true pose than under wrong ones (``docs/model.md``).

Radial bin centres are ``linspace(0, max, R)`` (:func:`radial_bin_centres`); ``sigma =
depth_std`` is clamped at 1e-3 m. The Laplace form matches the L1 depth term and is robust to
teacher outliers.

height: Appendix B.3 (:func:`height_target`, :func:`height_loss`) by default
(``loss.height_target: paper``); ``camera_anchored`` (non-paper) is :func:`height_target_camera`.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from geosem.geometry import SE2, BEVGrid, SatelliteCanvas
from geosem.losses.bev_targets import _canvas_mpp, sat_to_grid, warp_sat_to_grd
from geosem.losses.reduce import pooled_mean, pooled_ratio

BIG_M = 1.0e6  # "no surface" distance used by the min-pooling


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``x`` over ``mask`` in the global batch (0 when empty; masked entries may be non-finite)."""
    return pooled_mean(x, mask)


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


def pixel_cells(hg: int, wg: int, size: tuple[int, int], device=None) -> torch.Tensor:
    """Feature cell of every pixel of an ``hg x wg`` image on an ``h x w`` map: ``[hg * wg]`` long.

    Pixel ``(v, u)`` belongs to cell ``(floor(v h / hg), floor(u w / wg))``, flattened row-major.
    """
    h, w = size
    rows = torch.div(torch.arange(hg, device=device) * h, hg, rounding_mode="floor")
    cols = torch.div(torch.arange(wg, device=device) * w, wg, rounding_mode="floor")
    return (rows[:, None] * w + cols[None, :]).reshape(-1)


def depth_histogram(
    depth: torch.Tensor, valid: torch.Tensor, size: tuple[int, int], num_bins: int, max_m: float
) -> dict[str, torch.Tensor]:
    """Per-cell depth statistics of ``depth [B, Hg, Wg]`` on an ``h x w`` map (module docstring).

    Returns ``hist [B, R, h, w]`` (the soft target, sums to 1 where ``count > 0``, else 0),
    ``frac [B, h, w]`` (in-range share of the cell's pixels), ``count [B, h, w]`` (in-range
    pixels), ``mean [B, h, w]`` (mean in-range depth, 0 where none), and for
    :func:`cell_abs_deviation` the flattened ``cell [Hg * Wg]``, ``d [B, Hg * Wg]`` and
    ``in_range [B, Hg * Wg]``.
    """
    b, hg, wg = depth.shape
    h, w = size
    n_cells = h * w
    d = depth.float().reshape(b, -1)
    ok = (valid.bool().reshape(b, -1) & (d > 0) & (d <= max_m)).float()
    cell = pixel_cells(hg, wg, size, depth.device)
    step = max_m / (num_bins - 1)
    pos = (d / step).clamp(0.0, num_bins - 1.0)
    lo = pos.floor().clamp(max=num_bins - 2)
    frac_hi = pos - lo
    lo = lo.long()
    flat = cell[None] * num_bins + lo  # [B, P]
    hist = torch.zeros(b, n_cells * num_bins, device=depth.device)
    hist.scatter_add_(1, flat, ok * (1.0 - frac_hi)).scatter_add_(1, flat + 1, ok * frac_hi)
    count = torch.zeros(b, n_cells, device=depth.device).scatter_add_(1, cell[None].expand(b, -1), ok)
    total = torch.bincount(cell, minlength=n_cells).float().clamp_min(1.0)  # pixels per cell
    dsum = torch.zeros(b, n_cells, device=depth.device).scatter_add_(1, cell[None].expand(b, -1), ok * d)
    hist = hist.reshape(b, n_cells, num_bins) / count.clamp_min(1.0)[..., None]
    return {
        "hist": hist.permute(0, 2, 1).reshape(b, num_bins, h, w),
        "frac": (count / total).reshape(b, h, w),
        "count": count.reshape(b, h, w),
        "mean": (dsum / count.clamp_min(1.0)).reshape(b, h, w),
        "cell": cell, "d": d, "in_range": ok,
    }


def cell_abs_deviation(stats: dict[str, torch.Tensor], mu: torch.Tensor) -> torch.Tensor:
    """``E_p |d_p - mu|`` over each cell's in-range pixels: ``mu [B, h, w]`` -> ``[B, h, w]``."""
    b, h, w = mu.shape
    cell, d, ok = stats["cell"], stats["d"], stats["in_range"]
    mu_px = mu.reshape(b, -1)[:, cell]  # [B, P]
    dev = torch.zeros(b, h * w, device=mu.device, dtype=mu.dtype)
    dev = dev.scatter_add(1, cell[None].expand(b, -1), ok * (d - mu_px).abs())
    return (dev / stats["count"].reshape(b, -1).clamp_min(1.0)).reshape(b, h, w)


def weighted_mean(x: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """``sum(weight x) / sum(weight)`` over the global batch (0 when the weights are all 0; ``x``
    finite where weight > 0; ``weight`` carries no gradient)."""
    pos = weight > 0
    return pooled_ratio(torch.where(pos, x * weight, torch.zeros_like(x)).sum(), weight.sum(), floor=1e-12)


def _head_outputs(pred) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    return (
        pred["surface_logit"].float()[:, 0],  # [B, h, w]
        pred["radial_logits"].float(),  # [B, R, h, w]
        pred["depth_mean"].float()[:, 0],
        pred["depth_std"].float()[:, 0].clamp_min(1e-3),
    )


def depth_losses_histogram(pred, depth, valid, max_m: float) -> dict[str, torch.Tensor]:
    """``loss.depth_target: histogram`` (default): the soft per-cell target (module docstring)."""
    surface_logit, logits, mu, sigma = _head_outputs(pred)
    st = depth_histogram(depth, valid, tuple(surface_logit.shape[-2:]), logits.shape[1], max_m)
    weight = st["frac"]  # in-range share; 0 for cells without an in-range pixel
    ce = -(st["hist"] * F.log_softmax(logits, dim=1)).sum(1)
    nll = cell_abs_deviation(st, mu.detach()) / sigma + torch.log(sigma)
    bce = F.binary_cross_entropy_with_logits(surface_logit, st["frac"], reduction="none")
    return {
        "surface": masked_mean(bce, torch.ones_like(bce, dtype=torch.bool)),
        "radial_dist": weighted_mean(ce, weight),
        "depth": weighted_mean((mu - st["mean"]).abs(), weight),
        "uncertainty": weighted_mean(nll, weight),
    }


def depth_losses_minpool_hat(pred, depth, valid, max_m: float) -> dict[str, torch.Tensor]:
    """``loss.depth_target: minpool_hat``: min-pooled depth, two-bin hat (module docstring)."""
    surface_logit, logits, mu, sigma = _head_outputs(pred)
    d, ok = depth_to_feature_map(depth, valid, tuple(surface_logit.shape[-2:]))
    in_range = ok & (d <= max_m)
    bce = F.binary_cross_entropy_with_logits(surface_logit, in_range.float(), reduction="none")
    surface = masked_mean(bce, torch.ones_like(in_range))
    target = radial_soft_target(d, logits.shape[1], max_m).permute(0, 3, 1, 2)
    ce = -(target * F.log_softmax(logits, dim=1)).sum(1)
    nll = (d - mu.detach()).abs() / sigma + torch.log(sigma)
    return {
        "surface": surface,
        "radial_dist": masked_mean(ce, in_range),
        "depth": masked_mean((mu - d).abs(), in_range),
        "uncertainty": masked_mean(nll, in_range),
    }


DEPTH_TARGETS = {"histogram": depth_losses_histogram, "minpool_hat": depth_losses_minpool_hat}


def ground_depth_losses(
    pred, depth, valid, max_m: float, target: str = "histogram"
) -> dict[str, torch.Tensor]:
    """``surface``, ``radial_dist``, ``depth``, ``uncertainty`` under ``loss.depth_target``."""
    if target not in DEPTH_TARGETS:
        raise ValueError(f"unknown loss.depth_target {target!r}; known: {', '.join(DEPTH_TARGETS)}")
    return DEPTH_TARGETS[target](pred, depth, valid, max_m)


def gaussian_bins(index: torch.Tensor, n_z: int, sigma_bins: float) -> torch.Tensor:
    """Normalised Gaussian over ``n_z`` bins around the continuous ``index [B, 1, n, n]``.

    Returns ``[B, n_z, n, n]``.
    """
    k = torch.arange(n_z, device=index.device, dtype=torch.float32)[None, :, None, None]
    g = torch.exp(-0.5 * ((k - index) / sigma_bins) ** 2)
    return g / g.sum(1, keepdim=True)


def height_target(height: torch.Tensor, n: int, n_z: int, sigma_bins: float) -> torch.Tensor:
    """Gaussian soft height target on the satellite grid: ``[B, Hs, Ws]`` -> ``[B, n_z, n, n]``.

    Relative height ``h in [0, 1]``, bilinearly resized to ``n x n``, maps to the continuous bin
    index ``(n_z - 1) h``; the target is a Gaussian of ``sigma_bins`` over the ``n_z`` bins,
    normalised to sum 1 (paper App. B.3, ``loss.height_target: paper``).
    """
    h = sat_to_grid(height.float()[:, None], n, mode="bilinear").clamp(0.0, 1.0)
    return gaussian_bins((n_z - 1) * h, n_z, sigma_bins)


def height_under_camera(
    height: torch.Tensor, xy_cam_m: torch.Tensor, canvas: SatelliteCanvas
) -> torch.Tensor:
    """Relative height at the camera's tile position: ``height [B, Hs, Ws]``, ``xy [B, 2]`` -> ``[B]``."""
    b = height.shape[0]
    cv = _canvas_mpp(canvas, b, height.device)
    norm = cv.to_normalised(xy_cam_m.float().to(height.device)[:, None])  # [B, 1, 2]
    out = F.grid_sample(height.float()[:, None], norm[:, None], mode="bilinear", padding_mode="border",
                        align_corners=False)
    return out.reshape(b)


def height_target_camera(
    height: torch.Tensor, n: int, grid: BEVGrid, sigma_bins: float, h_cam: torch.Tensor,
    cam_height_m: torch.Tensor, span_m: float,
) -> torch.Tensor:
    """NON-PAPER ``loss.height_target: camera_anchored``: ``[B, Hs, Ws]`` -> ``[B, n_z, n, n]``.

    The ground under the camera (relative height ``h_cam [B]``) is put at ``z = -cam_height_m``
    (the road, camera frame) and relative heights are metric through ``span_m`` metres per unit:
    ``z = -cam_height + span_m (h - h_cam)``; the continuous bin index is
    ``(z - z_min) / (z_max - z_min) (n_z - 1)`` (clamped to the bins), then the paper's Gaussian.
    """
    if grid.z_max <= grid.z_min or grid.n_z < 2:
        raise ValueError(f"camera_anchored height target needs n_z >= 2 and z_max > z_min; got {grid}")
    h = sat_to_grid(height.float()[:, None], n, mode="bilinear").clamp(0.0, 1.0)
    cam = torch.as_tensor(cam_height_m, dtype=torch.float32, device=h.device).reshape(-1, 1, 1, 1)
    z = -cam + float(span_m) * (h - h_cam.float().reshape(-1, 1, 1, 1))
    index = ((z - grid.z_min) / (grid.z_max - grid.z_min) * (grid.n_z - 1)).clamp(0.0, grid.n_z - 1.0)
    return gaussian_bins(index, grid.n_z, sigma_bins)


def height_loss(
    weights: torch.Tensor, height: torch.Tensor, valid_grd: torch.Tensor, T_gt: SE2,
    grid: BEVGrid, canvas: SatelliteCanvas, n_sat: int, sigma_bins: float = 0.75, eps: float = 1e-8,
    target: torch.Tensor | None = None,
) -> torch.Tensor:
    """Paper eq. height-loss: ``-1 / (|Omega| log n_z) sum_Omega sum_k h_hat log max(w, eps)``.

    ``weights [B, n, n, n_z]``: the aggregation weights ``w_ijk``; ``height [B, Hs, Ws]``;
    ``valid_grd [B, n, n]``. ``Omega``: valid ground cells whose centre lies on the tile.
    ``target [B, n_z, n_sat, n_sat]``: the satellite-grid soft target (default: the paper's,
    :func:`height_target`; :func:`height_target_camera` for the non-paper option).
    """
    n_z = weights.shape[-1]
    if target is None:
        target = height_target(height, n_sat, n_z, sigma_bins)
    h_hat, inside = warp_sat_to_grd(target, T_gt, grid, canvas)  # [B, n_z, n, n]
    omega = inside & valid_grd.bool()
    logw = torch.log(weights.float().clamp_min(eps)).permute(0, 3, 1, 2)
    ce = -(h_hat * logw).sum(1)
    return masked_mean(ce, omega) / math.log(n_z)
