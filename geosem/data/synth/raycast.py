"""Exact ray casting into the 2.5-D heightfield world, vectorised per image column.

Every ray of one image column shares a horizontal direction (true for an equirectangular
panorama and for a level pinhole camera), so the surface heights along that horizontal line are
sampled once. A ray with elevation tangent ``t`` meets the surface at the first step ``k`` where
``(h_k - z_cam) / s_k >= t``; the running maximum of that ratio is monotone, so all rows of all
columns are answered by one ``searchsorted``. The hit is then refined exactly: the ray enters the
hit cell through a cell boundary (a facade when it is already below the cell's top there) or
meets the cell's flat top (roof, road, canopy).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geosem.data.synth.world import NO_SURFACE, SKY, World


@dataclass
class Hits:
    """Per-pixel results ``[H, W]`` (``xyz`` is ``[H, W, 3]`` in the city frame, z above road)."""

    depth: np.ndarray  # float32 radial distance, metres; 0 where invalid
    valid: np.ndarray  # bool: a surface within range
    cls: np.ndarray  # uint8 class of the hit cell, SKY where invalid
    xyz: np.ndarray  # float64 hit point
    side: np.ndarray  # bool: hit a vertical face (facade, tree side, kerb)
    normal_xy: np.ndarray  # float32 [H, W, 2] outward normal of a vertical face
    iy: np.ndarray  # int64 hit cell row
    ix: np.ndarray  # int64 hit cell col
    up: np.ndarray  # bool: the ray points upwards (sky rather than haze when invalid)


def column_directions(dirs: np.ndarray) -> np.ndarray:
    """``[H, W, 3]`` unit rays -> ``[W, 2]`` horizontal unit direction of each column."""
    hn = np.hypot(dirs[..., 0], dirs[..., 1])
    cols = np.arange(dirs.shape[1])
    ref = hn.argmax(axis=0)
    col_dir = dirs[ref, cols, :2] / hn[ref, cols][:, None]
    ok = hn > 1e-3
    cross = dirs[..., 0] * col_dir[None, :, 1] - dirs[..., 1] * col_dir[None, :, 0]
    dot = dirs[..., 0] * col_dir[None, :, 0] + dirs[..., 1] * col_dir[None, :, 1]
    if np.any(ok & ((np.abs(cross) > 1e-4 * hn) | (dot < 0))):
        raise ValueError("rays of an image column must share one azimuth (level camera expected)")
    return col_dir


def _march(world: World, o_xy, z_cam: float, col_dir: np.ndarray, ds: float, n: int):
    """Heights along each column's horizontal line: ``[W, N]`` ratios, cells, step distances."""
    s = ds * np.arange(1, n + 1)
    px = o_xy[0] + s[None, :] * col_dir[:, :1]
    py = o_xy[1] + s[None, :] * col_dir[:, 1:]
    iy, ix, inside = world.frame.index(px, py)
    h = np.where(inside, world.height[iy, ix], NO_SURFACE)
    return (h - z_cam) / s[None, :], iy, ix, s


def cast(world: World, o_xy, z_cam: float, dirs: np.ndarray, max_range: float) -> Hits:
    """Cast ``[H, W, 3]`` unit rays (city frame) from ``(o_xy, z_cam)``; returns :class:`Hits`."""
    f = world.frame
    hgt, wid, _ = dirs.shape
    col_dir = column_directions(dirs)
    ds = f.res / 2
    n = int(np.ceil(max_range / ds))
    ratio, iy_s, ix_s, s = _march(world, o_xy, z_cam, col_dir, ds, n)
    cols = np.arange(wid)
    key = np.arctan(np.maximum.accumulate(ratio, axis=1)) + 4.0 * cols[:, None]
    hn = np.hypot(dirs[..., 0], dirs[..., 1])
    t = dirs[..., 2] / np.maximum(hn, 1e-12)
    q = np.arctan(t) + 4.0 * cols[None, :]
    k = np.searchsorted(key.ravel(), q.ravel(), side="left").reshape(hgt, wid) - cols[None, :] * n
    hit = k < n
    kk = np.clip(k, 0, n - 1)
    jj = np.broadcast_to(cols[None, :], kk.shape)
    iyh, ixh = iy_s[jj, kk], ix_s[jj, kk]
    cam_iy, cam_ix, _ = f.index(np.array([o_xy[0]]), np.array([o_xy[1]]))
    prev = np.maximum(kk - 1, 0)
    iyp = np.where(kk > 0, iy_s[jj, prev], cam_iy[0])
    ixp = np.where(kk > 0, ix_s[jj, prev], cam_ix[0])
    s_k = s[kk]
    s_prev = s_k - ds
    dx, dy = col_dir[jj, 0], col_dir[jj, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        s_x = (f.x_min + f.res * np.maximum(ixp, ixh) - o_xy[0]) / dx
        s_y = (f.y_max - f.res * np.maximum(iyp, iyh) - o_xy[1]) / dy
    s_x = np.where(ixp != ixh, s_x, -np.inf)
    s_y = np.where(iyp != iyh, s_y, -np.inf)
    s_enter = np.maximum(s_x, s_y)
    s_enter = np.clip(np.where(np.isfinite(s_enter), s_enter, s_prev), s_prev, s_k)
    h_k = world.height[iyh, ixh].astype(np.float64)
    h_p = world.height[iyp, ixp].astype(np.float64)
    z_enter = z_cam + s_enter * t
    # the ray may meet the previous cell's top before it crosses into the hit cell
    in_prev = z_enter < h_p
    side = (z_enter < h_k) & ~in_prev
    h_top = np.where(in_prev, h_p, h_k)
    with np.errstate(divide="ignore", invalid="ignore"):
        s_top = np.where(t < 0, (h_top - z_cam) / t, s_enter)
    s_top = np.where(in_prev, np.clip(s_top, s_prev, s_enter), np.clip(s_top, s_enter, s_k))
    s_hit = np.where(side, s_enter, s_top)
    z_hit = np.where(side, z_enter, h_top)
    iyh, ixh = np.where(in_prev, iyp, iyh), np.where(in_prev, ixp, ixh)
    xyz = np.stack([o_xy[0] + s_hit * dx, o_xy[1] + s_hit * dy, z_hit], axis=-1)
    depth = np.sqrt(s_hit**2 + (z_hit - z_cam) ** 2)
    valid = hit & (depth <= max_range) & (depth > 0)
    x_face = s_x >= s_y
    normal = np.stack([np.where(x_face, -np.sign(dx), 0.0), np.where(x_face, 0.0, -np.sign(dy))], -1)
    return Hits(
        depth=np.where(valid, depth, 0.0).astype(np.float32),
        valid=valid,
        cls=np.where(valid, world.cls[iyh, ixh], SKY).astype(np.uint8),
        xyz=xyz,
        side=side & valid,
        normal_xy=normal.astype(np.float32),
        iy=iyh,
        ix=ixh,
        up=dirs[..., 2] > 0,
    )
