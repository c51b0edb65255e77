"""Per-pixel targets -> BEV-grid targets, and pose warps between the two BEV grids.

Satellite grids: an ``n_s x n_s`` map covering the whole tile; cell ``(r, c)`` is centred at
pixel ``((r + 0.5) Hs / n_s, (c + 0.5) Ws / n_s)`` (``SatelliteCanvas.cell_centres_m``), which is
the ``align_corners=False`` convention of ``interpolate`` / ``grid_sample``. Ground grids: the
:class:`BEVGrid` whose outer cell centres are ``-1`` / ``+1`` in ``align_corners=True`` terms.

Lifting (:func:`lift_grd_to_bev`): every valid ground pixel is lifted to the 3-D surface point
``depth * ray`` and binned (nearest cell, any height) into the BEV grid; the BEV target is the
mean of the lifted per-pixel values. **Visibility** is the presence of observed surface: 1
for a cell that received at least one valid surface point, else 0 (resolution-independent,
unlike a point count; a cell with no observed surface has no target at all).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from geosem.geometry import SE2, BEVGrid, EquirectCamera, PinholeCamera, SatelliteCanvas


def sat_to_grid(values: torch.Tensor, n: int, mode: str = "area") -> torch.Tensor:
    """Resize satellite per-pixel values ``[B, C, Hs, Ws]`` to the ``n x n`` cell grid.

    ``mode``: ``area`` (mean over each cell's pixels; semantics) or ``bilinear``
    (``align_corners=False``; the paper's height target).
    """
    if mode == "area":
        return F.adaptive_avg_pool2d(values.float(), (n, n))
    if mode == "bilinear":
        return F.interpolate(values.float(), size=(n, n), mode="bilinear", align_corners=False)
    raise ValueError(f"sat_to_grid: unknown mode '{mode}'; known: area, bilinear")


def ground_rays(camera, hg: int, wg: int, b: int, device=None) -> torch.Tensor:
    """Unit ray of every ground pixel centre, ground frame: ``[B, Hg, Wg, 3]``.

    ``camera``: ``'equirect'`` or pinhole intrinsics ``K [B, 3, 3]`` at the ``Hg x Wg`` size.
    """
    if isinstance(camera, str):
        if camera != "equirect":
            raise ValueError(f"camera '{camera}': pass 'equirect' or the pinhole intrinsics K [B, 3, 3]")
        uv = EquirectCamera(hg, wg).pixel_centres_uv().to(device)
        return EquirectCamera.rays(uv)[None].expand(b, -1, -1, -1)
    K = torch.as_tensor(camera, dtype=torch.float32, device=device)
    if K.shape != (b, 3, 3):
        raise ValueError(f"pinhole intrinsics: expected K [{b}, 3, 3], got {tuple(K.shape)}")
    v, u = torch.meshgrid(torch.arange(hg, device=device, dtype=torch.float32),
                          torch.arange(wg, device=device, dtype=torch.float32), indexing="ij")
    uv = torch.stack([u, v], dim=-1)  # pixel centres at integers (OpenCV)
    return torch.stack([PinholeCamera(K[i], hg, wg).rays(uv) for i in range(b)])


def lift_grd_to_bev(
    values: torch.Tensor, depth: torch.Tensor, valid: torch.Tensor, camera, grid: BEVGrid
) -> tuple[torch.Tensor, torch.Tensor]:
    """Average per-pixel ``values [B, C, Hg, Wg]`` into BEV cells by their surface points.

    ``depth [B, Hg, Wg]``: radial distance along each ray (m); ``valid [B, Hg, Wg]``.
    Returns ``bev [B, C, rows, n]`` (0 where nothing was observed) and ``visibility [B, rows, n]``
    (see the module docstring).
    """
    b, c, hg, wg = values.shape
    shape, cells = grid.shape, grid.cells
    rays = ground_rays(camera, hg, wg, b, values.device)
    xyz = rays * depth.float()[..., None]
    flat, inside = grid.nearest_cell(xyz[..., :2])
    inside = inside & valid.bool() & (depth > 0)
    flat = flat.reshape(b, -1)
    w = inside.reshape(b, -1).float()
    count = torch.zeros(b, cells, device=values.device).scatter_add_(1, flat, w)
    vals = values.float().reshape(b, c, -1) * w[:, None]
    sums = torch.zeros(b, c, cells, device=values.device)
    sums = sums.scatter_add_(2, flat[:, None].expand(-1, c, -1), vals)
    bev = sums / count.clamp_min(1.0)[:, None]
    return bev.reshape(b, c, *shape), (count > 0).float().reshape(b, *shape)


def _canvas_mpp(canvas: SatelliteCanvas, b: int, device=None) -> SatelliteCanvas:
    """A canvas whose ``mpp`` is a ``[B, 1]`` tensor (broadcasts over ``[B, N]`` points)."""
    mpp = torch.as_tensor(canvas.mpp, dtype=torch.float32).to(device)
    mpp = mpp.reshape(-1, 1).expand(b, 1) if mpp.numel() in (1, b) else None
    if mpp is None:
        raise ValueError(f"canvas mpp must be a float or a [B={b}] tensor, got {canvas.mpp!r}")
    return SatelliteCanvas(canvas.height, canvas.width, mpp)


def _inside(norm: torch.Tensor) -> torch.Tensor:
    return (norm.abs() <= 1.0 + 1e-6).all(-1)


def warp_sat_to_grd(
    field_sat: torch.Tensor, T_sat_from_grd: SE2, grid: BEVGrid, canvas: SatelliteCanvas
) -> tuple[torch.Tensor, torch.Tensor]:
    """Bilinearly sample a satellite-grid field ``[B, C, n_s, n_s]`` at the ground cells.

    Returns ``[B, C, rows, n]`` and ``valid [B, rows, n]`` (the ground cell centre lies on the tile).
    """
    b = field_sat.shape[0]
    cv = _canvas_mpp(canvas, b, field_sat.device)
    xy_grd = grid.cell_centres_m().to(field_sat.device).reshape(1, -1, 2).expand(b, -1, -1)
    xy_sat = T_sat_from_grd.to(field_sat.device).apply(xy_grd)
    norm = cv.to_normalised(xy_sat.float())  # [B, N, 2]
    out = F.grid_sample(field_sat.float(), norm[:, None], mode="bilinear", padding_mode="border",
                        align_corners=False)
    return out.reshape(b, -1, *grid.shape), _inside(norm).reshape(b, *grid.shape)


def warp_grd_to_sat(
    field_grd: torch.Tensor, T_sat_from_grd: SE2, grid: BEVGrid, canvas: SatelliteCanvas,
    n_sat: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Bilinearly sample a ground-grid field ``[B, C, rows, n]`` at the satellite cells.

    Returns ``[B, C, n_sat, n_sat]`` and ``valid [B, n_sat, n_sat]`` (the satellite cell centre
    lies within the ground grid's outer cell centres).
    """
    b = field_grd.shape[0]
    n_sat = n_sat or field_grd.shape[-1]
    cv = _canvas_mpp(canvas, b, field_grd.device)
    unit = SatelliteCanvas(cv.height, cv.width, 1.0).cell_centres_m(n_sat).to(field_grd.device)
    xy_sat = unit.reshape(1, -1, 2) * cv.mpp[:, :, None]
    xy_grd = T_sat_from_grd.to(field_grd.device).inverse().apply(xy_sat)
    norm = grid.to_normalised(xy_grd)
    out = F.grid_sample(field_grd.float(), norm[:, None], mode="bilinear", padding_mode="border",
                        align_corners=True)
    return out.reshape(b, -1, n_sat, n_sat), _inside(norm).reshape(b, n_sat, n_sat)
