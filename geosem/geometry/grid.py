"""The metric BEV query grid (ground frame): cells <-> metres, 3-D query points."""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class BEVGrid:
    """``n x n`` cells with centres over ``[-extent, extent]`` m and ``n_z`` heights.

    Defaults are GS-FG^2's: 41 cells over [-35.5, 35.5] m (pitch 71/40 m), 11 heights over
    [-10, 10] m relative to the camera.
    """

    n: int = 41
    extent: float = 35.5
    n_z: int = 11
    z_min: float = -10.0
    z_max: float = 10.0

    @property
    def pitch(self) -> float:
        return 2.0 * self.extent / (self.n - 1)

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
        """Ground ``(x, y)`` of every cell centre: ``[n, n, 2]``."""
        idx = torch.arange(self.n, dtype=torch.float32)
        rc = torch.stack(torch.meshgrid(idx, idx, indexing="ij"), dim=-1)
        return self.cell_to_metres(rc)

    def queries(self) -> torch.Tensor:
        """3-D query points ``q_ijk`` in the ground frame: ``[n, n, n_z, 3]``."""
        xy = self.cell_centres_m()[:, :, None, :].expand(self.n, self.n, self.n_z, 2)
        z = self.heights()[None, None, :, None].expand(self.n, self.n, self.n_z, 1)
        return torch.cat([xy, z], dim=-1)

    def to_normalised(self, xy: torch.Tensor) -> torch.Tensor:
        """Ground metres -> ``grid_sample`` coordinates over an ``n x n`` map whose cell centres
        are the grid's (``align_corners=True`` semantics: ``-1`` is the first centre)."""
        rc = self.metres_to_cell(xy)
        return torch.stack([2 * rc[..., 1] / (self.n - 1) - 1, 2 * rc[..., 0] / (self.n - 1) - 1], -1)
