"""Metric scale of relative ground depth from the camera height (paper, Appendix B.3).

For every valid ray pointing down (``d_z < 0``, ``d`` the unit ray in the ground frame from
``geosem.geometry``), the vertical drop of its surface point is ``depth * (-d_z)``; on a flat
road it equals the camera height. The scale is

    s = cam_height_m / P95(vertical drops of valid downward rays with row v > 0.55 H),

widened to all valid downward rays when fewer than 32 remain there; metric depth = s * relative.
A wall or a car below the horizon gives a *smaller* drop than the road, so a high percentile of
the drops picks the road.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

LOWER_FRACTION = 0.55  # rows whose centre lies below this fraction of the image height
MIN_CANDIDATES = 32  # fewer lower-region candidates than this: use every valid downward ray
PERCENTILE = 95.0


@dataclass(frozen=True)
class ScaleResult:
    scale: float  # metres per relative-depth unit (0 when no downward ray was valid)
    n_used: int  # candidate rays the percentile was taken over
    widened: bool  # True when the lower region had fewer than MIN_CANDIDATES rays


def equirect_rays(height: int, width: int) -> np.ndarray:
    """Unit ground-frame directions of every pixel centre of a panorama: ``[H, W, 3]``."""
    from geosem.geometry import EquirectCamera

    cam = EquirectCamera(height, width)
    return EquirectCamera.rays(cam.pixel_centres_uv()).numpy()


def pinhole_rays(K: np.ndarray, height: int, width: int) -> np.ndarray:
    """Unit ground-frame directions of every pixel centre (integers, OpenCV): ``[H, W, 3]``."""
    import torch

    from geosem.geometry import PinholeCamera

    cam = PinholeCamera(torch.as_tensor(K, dtype=torch.float32), height, width)
    v, u = torch.meshgrid(torch.arange(height, dtype=torch.float32),
                          torch.arange(width, dtype=torch.float32), indexing="ij")
    return cam.rays(torch.stack([u, v], dim=-1)).numpy()


def recover_scale(depth_rel: np.ndarray, valid: np.ndarray, rays_grd: np.ndarray, cam_height_m: float,
                  lower_fraction: float = LOWER_FRACTION, min_candidates: int = MIN_CANDIDATES,
                  percentile: float = PERCENTILE) -> ScaleResult:
    """Scale of ``depth_rel [H, W]`` (radial, relative) from rays ``[H, W, 3]`` and ``valid [H, W]``."""
    h = depth_rel.shape[0]
    down = valid & (rays_grd[..., 2] < 0) & np.isfinite(depth_rel) & (depth_rel > 0)
    drop = depth_rel * (-rays_grd[..., 2])
    row_centre = (np.arange(h) + 0.5) / h
    lower = down & (row_centre > lower_fraction)[:, None]
    widened = int(lower.sum()) < min_candidates
    pick = down if widened else lower
    if not pick.any():
        return ScaleResult(0.0, 0, widened)
    p = float(np.percentile(drop[pick], percentile))
    return ScaleResult(cam_height_m / p if p > 0 else 0.0, int(pick.sum()), widened)


def metric_depth(depth_rel: np.ndarray, rays_grd: np.ndarray, cam_height_m: float,
                 max_depth_m: float, valid: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """The ``grd_depth`` tensors: metric radial depth, validity (finite, > 0, <= max) and scale."""
    depth_rel = depth_rel.astype(np.float32)
    ok = np.isfinite(depth_rel) & (depth_rel > 0)
    if valid is not None:
        ok &= valid
    res = recover_scale(depth_rel, ok, rays_grd, cam_height_m)
    depth_m = np.where(ok, depth_rel * res.scale, 0.0).astype(np.float32)
    ok &= (depth_m > 0) & (depth_m <= max_depth_m)
    depth_m[~ok] = 0.0
    return {"depth_m": depth_m, "valid": ok.astype(np.uint8), "scale": np.array([res.scale], np.float32)}


def radial_from_disparity(disparity: np.ndarray, rays_grd: np.ndarray, eps: float = 1e-3) -> np.ndarray:
    """Relative radial distance from affine-invariant disparity (Depth Anything V2, pinhole).

    Approximation: the disparity's unknown shift is ignored, so z-depth ~ 1 / disparity. The
    disparity is first divided by its maximum (``eps`` is then relative: nothing is farther than
    ``1 / eps`` times the nearest point). Radial = z-depth / cos(angle to the optical axis), and the
    optical axis is ``+y_grd``, so the cosine is the ray's ``y`` component.
    """
    d = np.nan_to_num(disparity.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    peak = float(d.max())
    if peak <= 0:
        return np.zeros_like(d)
    z_rel = 1.0 / np.maximum(d / peak, eps)
    return (z_rel / np.clip(rays_grd[..., 1], 1e-6, None)).astype(np.float32)
