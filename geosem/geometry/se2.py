"""Batched planar rigid transforms (see the package docstring for the yaw convention)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch


def yaw_matrix(yaw_rad: torch.Tensor) -> torch.Tensor:
    """``R(yaw)`` of shape ``[..., 2, 2]``: clockwise rotation, compass yaw (0 = north)."""
    c, s = torch.cos(yaw_rad), torch.sin(yaw_rad)
    row0 = torch.stack([c, s], dim=-1)
    row1 = torch.stack([-s, c], dim=-1)
    return torch.stack([row0, row1], dim=-2)


@dataclass
class SE2:
    """A batch of transforms ``T_a_from_b``: ``p_a = R @ p_b + t``.

    ``R``: ``[B, 2, 2]``, ``t``: ``[B, 2]``. ``R`` is kept as a matrix so that composition and
    inversion are exact; :attr:`yaw_deg` reads the compass yaw back.
    """

    R: torch.Tensor
    t: torch.Tensor

    @classmethod
    def from_yaw_t(cls, yaw_deg: torch.Tensor, t: torch.Tensor) -> SE2:
        yaw_deg = torch.as_tensor(yaw_deg, dtype=torch.float32)
        t = torch.as_tensor(t, dtype=torch.float32)
        return cls(yaw_matrix(torch.deg2rad(yaw_deg.reshape(-1))), t.reshape(-1, 2))

    @classmethod
    def identity(cls, batch: int = 1, device=None) -> SE2:
        eye = torch.eye(2, device=device).expand(batch, 2, 2).clone()
        return cls(eye, torch.zeros(batch, 2, device=device))

    @property
    def yaw_deg(self) -> torch.Tensor:
        """Compass yaw in degrees, ``[-180, 180)``; ``R = [[c, s], [-s, c]]``."""
        yaw = torch.rad2deg(torch.atan2(self.R[..., 0, 1], self.R[..., 0, 0]))
        return wrap_deg_tensor(yaw)

    def __len__(self) -> int:
        return self.t.shape[0]

    def compose(self, other: SE2) -> SE2:
        """``self @ other``: ``T_a_from_b @ T_b_from_c -> T_a_from_c``."""
        R = self.R @ other.R
        t = torch.einsum("bij,bj->bi", self.R, other.t) + self.t
        return SE2(R, t)

    __matmul__ = compose

    def inverse(self) -> SE2:
        Rt = self.R.transpose(-1, -2)
        return SE2(Rt, -torch.einsum("bij,bj->bi", Rt, self.t))

    def apply(self, p: torch.Tensor) -> torch.Tensor:
        """Transform points ``p`` of shape ``[B, N, 2]`` (or ``[B, 2]``)."""
        if p.dim() == 2:
            return torch.einsum("bij,bj->bi", self.R, p) + self.t
        return torch.einsum("bij,bnj->bni", self.R, p) + self.t[:, None, :]

    def to(self, *args, **kwargs) -> SE2:
        return SE2(self.R.to(*args, **kwargs), self.t.to(*args, **kwargs))


def wrap_deg_tensor(a: torch.Tensor) -> torch.Tensor:
    """Wrap angles in degrees to ``[-180, 180)``."""
    return torch.remainder(a + 180.0, 360.0) - 180.0


def angle_error_deg(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Absolute angular difference in ``[0, 180]`` degrees (359 vs 1 gives 2)."""
    d = torch.remainder(torch.abs(a - b), 360.0)
    return torch.minimum(d, 360.0 - d)


def deg2rad(x: float) -> float:
    return x * math.pi / 180.0
