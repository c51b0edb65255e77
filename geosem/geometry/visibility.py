"""Visible-surface geometry on the BEV grid (ViewBridge's Surface Model, docs/model.md).

A column ``(i, j)`` of the ``rows x n`` grid (``BEVGrid``, camera at the origin, heights relative to
the camera) carries one surface point at height ``h_ij`` and horizontal distance ``r_ij``. The
camera sees it unless a nearer surface on the same horizontal ray rises above the line of sight:
the line from the camera through a nearer point ``(t r_ij, h(t p_ij))`` (``0 < t < 1``) reaches
distance ``r_ij`` at height ``h(t p_ij) / t``. The **occlusion depth**

    d_ij = max_t h(t p_ij) / t - h_ij        (metres; > 0: occluded, < 0: visible)

is evaluated at ``samples`` points along the ray between one pitch from the camera (the camera's
own cell is not an occluder) and 1.5 pitches before the cell (so bilinear reads of the height
map never include the cell itself); a cell with no such point (closer than 2.5 pitches) has
``d = -inf`` (nothing can hide it). The height map is read bilinearly at the cell-centre
convention of ``BEVGrid.to_normalised``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from geosem.geometry.grid import BEVGrid


def ray_samples(grid: BEVGrid, samples: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Points between the camera and every cell: ``(xy_norm [n*n, S, 2], t [n*n, S], ok [n*n, S])``.

    ``xy_norm``: ``grid_sample`` coordinates of ``t p_ij`` (``p_ij`` the cell centre, metres);
    ``t`` its fraction of the way to the cell; ``ok`` false where the cell has no sample (then
    ``t`` is 1 and ``xy_norm`` the cell itself, never used)."""
    if samples < 1:
        raise ValueError(f"ray_samples: samples must be >= 1, got {samples}")
    xy = grid.cell_centres_m().reshape(-1, 1, 2)  # [N, 1, 2]
    r = xy.norm(dim=-1)  # [N, 1]
    pitch = grid.pitch
    near, far = pitch, r - 1.5 * pitch  # distances along the ray, metres
    frac = (torch.arange(samples, dtype=torch.float32) + 0.5) / samples  # [S]
    rho = near + (far - near) * frac  # [N, S]
    ok = (far > near).expand_as(rho)
    t = torch.where(ok, rho / r.clamp_min(1e-6), torch.ones_like(rho))
    return grid.to_normalised(xy * t[..., None]), t, ok


def occlusion_depth(height: torch.Tensor, grid: BEVGrid, samples: int) -> torch.Tensor:
    """``height [B, rows, n]`` (metres, relative to the camera) -> occlusion depth ``d [B, rows, n]``
    (module docstring; ``-inf`` for cells closer than 2.5 pitches)."""
    b, shape = height.shape[0], grid.shape
    if tuple(height.shape[1:]) != shape:
        raise ValueError(f"occlusion_depth: height is {tuple(height.shape)}, "
                         f"expected [B, {shape[0]}, {shape[1]}]")
    xy_norm, t, ok = (x.to(height.device) for x in ray_samples(grid, samples))
    g = xy_norm.to(height.dtype)[None].expand(b, -1, -1, -1)  # [B, N, S, 2]
    h_t = F.grid_sample(height[:, None], g, mode="bilinear", padding_mode="border", align_corners=True)[:, 0]
    sight = torch.where(ok, h_t / t.to(height.dtype), torch.full_like(h_t, float("-inf")))  # [B, N, S]
    return sight.amax(dim=-1).reshape(b, *shape) - height
