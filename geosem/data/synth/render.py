"""Ground images (equirectangular panorama, pinhole) and satellite tiles of a :class:`World`."""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import torch

from geosem.data.synth.raycast import Hits, cast
from geosem.data.synth.world import BUILDING, N_CLASSES, VEGETATION, World
from geosem.geometry import EquirectCamera, PinholeCamera, SatelliteCanvas
from geosem.geometry.se2 import yaw_matrix

HAZE_M = 350.0  # distance of 63% atmospheric haze


@lru_cache(maxsize=8)
def _pano_rays(height: int, width: int) -> np.ndarray:
    cam = EquirectCamera(height, width)
    rays = cam.rays(cam.pixel_centres_uv().double()).numpy()
    rays.setflags(write=False)
    return rays


def pano_rays(height: int, width: int) -> np.ndarray:
    """``[H, W, 3]`` ground-frame rays of a panorama (east-north-up when north-aligned)."""
    return _pano_rays(height, width)


@lru_cache(maxsize=8)
def _pinhole_grd_rays(K: tuple, height: int, width: int) -> torch.Tensor:
    cam = PinholeCamera(torch.tensor(K, dtype=torch.float64).reshape(3, 3), height, width)
    v, u = torch.meshgrid(
        torch.arange(height, dtype=torch.float64), torch.arange(width, dtype=torch.float64), indexing="ij"
    )
    return cam.rays(torch.stack([u, v], -1))


def pinhole_rays(K: np.ndarray, height: int, width: int, yaw_deg: float) -> np.ndarray:
    """``[H, W, 3]`` rays of a level pinhole camera, rotated into the city frame by ``yaw_deg``."""
    d_grd = _pinhole_grd_rays(tuple(np.asarray(K, np.float64).ravel().tolist()), height, width)
    R = yaw_matrix(torch.tensor(np.radians(yaw_deg), dtype=torch.float64))  # p_sat = R p_grd
    xy_sat = torch.einsum("ij,hwj->hwi", R, d_grd[..., :2])
    return torch.cat([xy_sat, d_grd[..., 2:]], -1).numpy()


def _facade_colour(world: World, hits: Hits) -> np.ndarray:
    tab = world.facades
    d = np.clip(world.design[hits.iy, hits.ix], 0, None)
    x, y, z = hits.xyz[..., 0], hits.xyz[..., 1], hits.xyz[..., 2]
    along = np.where(np.abs(hits.normal_xy[..., 0]) > 0, y, x)
    u = np.mod(along / tab["bay_w"][d], 1.0)
    v = np.mod(z / tab["floor_h"][d], 1.0)
    roof_h = world.height[hits.iy, hits.ix]
    win = (u > 0.25) & (u < 0.75) & (v > 0.3) & (v < 0.8) & (z < roof_h - 0.8) & (z > 1.0)
    return np.where(win[..., None], tab["window"][d], tab["rgb"][d])


def colour_hits(world: World, hits: Hits, dirs: np.ndarray) -> np.ndarray:
    """Linear RGB ``[H, W, 3]`` in [0, 1] of every ray."""
    import cv2

    row, col = world.frame.continuous(hits.xyz[..., 0], hits.xyz[..., 1])
    mx, my = (col - 0.5).astype(np.float32), (row - 0.5).astype(np.float32)
    lit_top = cv2.remap(world.lit, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    lambert = np.clip(hits.normal_xy @ world.sun[:2].astype(np.float32), 0, 1)[..., None]
    side_shade = 0.5 + 0.5 * lambert
    side_rgb = world.albedo[hits.iy, hits.ix] * 0.8
    facade = _facade_colour(world, hits)
    side_rgb = np.where((hits.cls == BUILDING)[..., None], facade, side_rgb)
    leafy = 0.8 + 0.2 * np.sin(hits.xyz[..., 2] * 7.0 + hits.xyz[..., 0] * 5.0 + hits.xyz[..., 1] * 3.0)
    side_rgb = np.where((hits.cls == VEGETATION)[..., None], side_rgb * leafy[..., None], side_rgb)
    rgb = np.where(hits.side[..., None], side_rgb * side_shade, lit_top)
    fog = np.exp(-hits.depth / HAZE_M)[..., None]
    sky = np.asarray(world.style.sky_rgb)
    haze = 0.5 * sky + 0.5 * np.array([0.85, 0.85, 0.85])
    rgb = rgb * fog + haze * (1 - fog)
    elev = np.clip(dirs[..., 2], 0, 1)[..., None]
    sky_rgb = haze + (sky - haze) * np.sqrt(elev)
    return np.where(hits.valid[..., None], rgb, np.where(hits.up[..., None], sky_rgb, haze))


def to_uint8(rgb: np.ndarray, ss: int, rng: np.random.Generator, noise: float = 0.015) -> np.ndarray:
    """Area-average ``ss x ss`` blocks, apply a random exposure and sensor noise, quantise."""
    h, w = rgb.shape[0] // ss, rgb.shape[1] // ss
    rgb = rgb.reshape(h, ss, w, ss, 3).mean(axis=(1, 3))
    rgb = rgb * rng.uniform(0.9, 1.1) + rng.normal(0, noise, rgb.shape)
    return (np.clip(rgb, 0, 1) * 255 + 0.5).astype(np.uint8)


def render_ground(
    world: World, o_xy, z_cam: float, rays_fn, size_hw, ss: int, max_range: float, rng: np.random.Generator
) -> tuple[np.ndarray, Hits]:
    """RGB uint8 ``[H, W, 3]`` rendered at ``ss`` x supersampling, and exact hits at 1x."""
    h, w = size_hw
    dirs1 = rays_fn(h, w)
    hits1 = cast(world, o_xy, z_cam, dirs1, max_range)
    if ss == 1:
        return to_uint8(colour_hits(world, hits1, dirs1), 1, rng), hits1
    dirs = rays_fn(h * ss, w * ss)
    rgb = colour_hits(world, cast(world, o_xy, z_cam, dirs, max_range), dirs)
    return to_uint8(rgb, ss, rng), hits1


def _sample_points(world: World, centre_xy, size: int, mpp: float, sub: int):
    """City-frame sample points of a north-up tile: ``[S*sub, S*sub]`` x and y."""
    n = size * sub
    canvas = SatelliteCanvas(n, n, mpp / sub)
    c = torch.arange(n, dtype=torch.float64) + 0.5
    en = canvas.to_metres(torch.stack([c, c], -1)).numpy()  # east depends on col, north on row
    x, y = np.broadcast_arrays(centre_xy[0] + en[None, :, 0], centre_xy[1] + en[:, None, 1])
    return x, y


def _block_mean(a: np.ndarray, sub: int) -> np.ndarray:
    n = a.shape[0] // sub
    return a.reshape(n, sub, n, sub, *a.shape[2:]).mean(axis=(1, 3))


def render_tile(world: World, centre_xy, size: int, mpp: float, rng: np.random.Generator) -> dict:
    """A north-up orthographic tile centred at ``centre_xy`` (city metres), ``mpp`` metres/pixel.

    Returns ``rgb`` uint8 ``[S, S, 3]``, ``probs`` float32 ``[3, S, S]`` (area fractions of
    each class), ``height_m`` float32 ``[S, S]`` (surface height at each pixel centre).
    """
    import cv2

    sub = int(np.clip(np.ceil(mpp / world.frame.res), 1, 6))
    x, y = _sample_points(world, centre_xy, size, mpp, sub)
    row, col = world.frame.continuous(x, y)
    mx, my = (col - 0.5).astype(np.float32), (row - 0.5).astype(np.float32)
    lit = cv2.remap(world.lit, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    tint = np.asarray(world.style.sat_tint, np.float32)
    rgb = _block_mean(lit, sub) * tint
    rgb = cv2.GaussianBlur(rgb, (0, 0), 0.6) ** 1.1 * 1.08
    iy, ix, inside = world.frame.index(x, y)
    cls = np.where(inside, world.cls[iy, ix], 255)
    onehot = np.stack([cls == c for c in range(N_CLASSES)], 0).astype(np.float32)
    probs = np.stack([_block_mean(p, sub) for p in onehot], 0)
    xc, yc = _sample_points(world, centre_xy, size, mpp, 1)
    iy, ix, inside = world.frame.index(xc, yc)
    height_m = np.where(inside, world.height[iy, ix], 0.0).astype(np.float32)
    return {"rgb": to_uint8(rgb, 1, rng, noise=0.02), "probs": probs, "height_m": height_m}
