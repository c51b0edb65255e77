"""The metric BEV query grid (ground frame): cells <-> metres, 3-D query points."""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class BEVGrid:
    """``rows x n`` cells with centres over ``[-extent, extent]`` m and ``n_z`` heights.

    Defaults are GS-FG^2's: 41 x 41 cells over [-35.5, 35.5] m (pitch 71/40 m), 11 heights over
    [-10, 10] m relative to the camera. ``front_only`` keeps the first ``n // 2 + 1`` rows of that
    grid: the cells in front of the camera (``y >= 0``, forward; the last row passes through the
    camera, ``y = 0``), every column (``x`` over ``[-extent, extent]``): FG^2's KITTI grid
    (``create_metric_grid(..., only_front=True)``: 21 x 41 cells over 99 m for a front camera).
    ``n`` must then be odd, so that the camera row is a row of cell centres.
    """

    n: int = 41
    extent: float = 35.5
    n_z: int = 11
    z_min: float = -10.0
    z_max: float = 10.0
    front_only: bool = False

    def __post_init__(self) -> None:
        if self.front_only and self.n % 2 == 0:
            raise ValueError(f"model.grid.front_only needs an odd model.grid.n (the camera row is a row "
                             f"of cell centres), got n={self.n}")

    @property
    def pitch(self) -> float:
        return 2.0 * self.extent / (self.n - 1)

    @property
    def rows(self) -> int:
        """Cell rows: ``n``, or ``n // 2 + 1`` with ``front_only`` (from ``y = extent`` to ``y = 0``)."""
        return self.n // 2 + 1 if self.front_only else self.n

    @property
    def shape(self) -> tuple[int, int]:
        """``(rows, cols)`` of every ground-grid array (``[B, C, rows, n]``)."""
        return self.rows, self.n

    @property
    def cells(self) -> int:
        return self.rows * self.n

    def heights(self) -> torch.Tensor:
        return torch.linspace(self.z_min, self.z_max, self.n_z)

    def cell_to_metres(self, rc: torch.Tensor) -> torch.Tensor:
        """Continuous ``(row, col)`` ``[..., 2]`` -> ground ``(x, y)`` metres."""
        x = -self.extent + rc[..., 1] * self.pitch
        y = self.extent - rc[..., 0] * self.pitch
        return torch.stack([x, y], dim=-1)

    def metres_to_cell(self, xy: torch.Tensor) -> torch.Tensor:
        """Ground ``(x, y)`` metres -> continuous ``(row, col)``; integers are cell centres."""
        col = (xy[..., 0] + self.extent) / self.pitch
        row = (self.extent - xy[..., 1]) / self.pitch
        return torch.stack([row, col], dim=-1)

    def cell_centres_m(self) -> torch.Tensor:
        """Ground ``(x, y)`` of every cell centre: ``[rows, n, 2]``."""
        rows = torch.arange(self.rows, dtype=torch.float32)
        cols = torch.arange(self.n, dtype=torch.float32)
        rc = torch.stack(torch.meshgrid(rows, cols, indexing="ij"), dim=-1)
        return self.cell_to_metres(rc)

    def queries(self) -> torch.Tensor:
        """3-D query points ``q_ijk`` in the ground frame: ``[rows, n, n_z, 3]``."""
        r, c = self.shape
        xy = self.cell_centres_m()[:, :, None, :].expand(r, c, self.n_z, 2)
        z = self.heights()[None, None, :, None].expand(r, c, self.n_z, 1)
        return torch.cat([xy, z], dim=-1)

    def nearest_cell(self, xy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Ground metres ``[..., 2]`` -> the flat index ``row * n + col`` of the nearest cell
        (clamped) and whether the point lies within half a pitch of the grid's cell centres."""
        rc = torch.round(self.metres_to_cell(xy))
        r, c = rc.unbind(-1)
        inside = (r >= 0) & (r <= self.rows - 1) & (c >= 0) & (c <= self.n - 1)
        return r.clamp(0, self.rows - 1).long() * self.n + c.clamp(0, self.n - 1).long(), inside

    def to_normalised(self, xy: torch.Tensor) -> torch.Tensor:
        """Ground metres -> ``grid_sample`` coordinates over a ``rows x n`` map whose cell centres
        are the grid's (``align_corners=True`` semantics: ``-1`` is the first centre)."""
        rc = self.metres_to_cell(xy)
        return torch.stack([2 * rc[..., 1] / (self.n - 1) - 1, 2 * rc[..., 0] / (self.rows - 1) - 1], -1)
