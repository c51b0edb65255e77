"""Ground cameras: equirectangular panoramas and pinhole images (conventions: package docstring)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch


def roll_yaw_deg(k_columns: int, width: int) -> float:
    """Yaw change (degrees) of ``torch.roll(pano, shifts=-k, dims=-1)``: ``+360 k / W``."""
    return 360.0 * k_columns / width


@dataclass(frozen=True)
class EquirectCamera:
    """A full 360 x 180 degree panorama; ``width = 2 * height`` for the usual layout."""

    height: int
    width: int

    @staticmethod
    def project(p_grd: torch.Tensor, eps: float = 1e-6) -> tuple[torch.Tensor, torch.Tensor]:
        """Ground-frame points ``[..., 3]`` -> normalised ``(u, v)`` ``[..., 2]`` and validity.

        ``u`` is in ``[-1, 1)``; sampling code must wrap it horizontally (see
        :func:`geosem.geometry.cameras.wrap_u`). Points at the camera centre are invalid.
        """
        x, y, z = p_grd.unbind(-1)
        rho = torch.sqrt(x * x + y * y)
        phi = torch.atan2(x, y)  # clockwise from forward
        elev = torch.atan2(z, rho)
        uv = torch.stack([phi / math.pi, -2.0 * elev / math.pi], dim=-1)
        valid = (rho * rho + z * z) > eps * eps
        return uv, valid

    @staticmethod
    def rays(uv: torch.Tensor) -> torch.Tensor:
        """Normalised ``(u, v)`` ``[..., 2]`` -> unit directions ``[..., 3]`` in the ground frame."""
        phi = uv[..., 0] * math.pi
        elev = -uv[..., 1] * math.pi / 2.0
        ce = torch.cos(elev)
        return torch.stack([ce * torch.sin(phi), ce * torch.cos(phi), torch.sin(elev)], dim=-1)

    def pixel_centres_uv(self, height: int | None = None, width: int | None = None) -> torch.Tensor:
        """Normalised coordinates of every pixel centre: ``[H, W, 2]``."""
        h = height or self.height
        w = width or self.width
        u = (2 * torch.arange(w, dtype=torch.float32) + 1) / w - 1
        v = (2 * torch.arange(h, dtype=torch.float32) + 1) / h - 1
        vv, uu = torch.meshgrid(v, u, indexing="ij")
        return torch.stack([uu, vv], dim=-1)


def wrap_u(u: torch.Tensor) -> torch.Tensor:
    """Wrap normalised horizontal coordinates into ``[-1, 1)``."""
    return torch.remainder(u + 1.0, 2.0) - 1.0


@dataclass(frozen=True)
class PinholeCamera:
    """A forward-looking pinhole camera; ``K`` is ``[3, 3]`` (pixel centres at integers)."""

    K: torch.Tensor
    height: int
    width: int

    def scaled(self, height: int, width: int) -> PinholeCamera:
        """The same camera for an image resized to ``height`` x ``width``."""
        sx, sy = width / self.width, height / self.height
        K = self.K.clone().float()
        K[0, 0] *= sx
        K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
        K[1, 1] *= sy
        K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
        return PinholeCamera(K, height, width)

    @staticmethod
    def grd_to_cam(p_grd: torch.Tensor) -> torch.Tensor:
        x, y, z = p_grd.unbind(-1)
        return torch.stack([x, -z, y], dim=-1)

    @staticmethod
    def cam_to_grd(p_cam: torch.Tensor) -> torch.Tensor:
        x, y, z = p_cam.unbind(-1)
        return torch.stack([x, z, -y], dim=-1)

    def project(self, p_grd: torch.Tensor, eps: float = 1e-3) -> tuple[torch.Tensor, torch.Tensor]:
        """Ground points ``[..., 3]`` -> pixel ``(u, v)`` ``[..., 2]`` and validity ``[...]``."""
        p = self.grd_to_cam(p_grd)
        K = self.K.to(p)
        z = p[..., 2]
        zs = torch.where(z > eps, z, torch.full_like(z, eps))
        u = K[0, 0] * p[..., 0] / zs + K[0, 2]
        v = K[1, 1] * p[..., 1] / zs + K[1, 2]
        valid = (z > eps) & (u >= -0.5) & (u <= self.width - 0.5) & (v >= -0.5)
        valid &= v <= self.height - 0.5
        return torch.stack([u, v], dim=-1), valid

    def rays(self, uv: torch.Tensor) -> torch.Tensor:
        """Pixel ``(u, v)`` -> unit directions in the ground frame."""
        K = self.K.to(uv)
        x = (uv[..., 0] - K[0, 2]) / K[0, 0]
        y = (uv[..., 1] - K[1, 2]) / K[1, 1]
        d = torch.stack([x, y, torch.ones_like(x)], dim=-1)
        return self.cam_to_grd(d / d.norm(dim=-1, keepdim=True))

    def to_normalised(self, uv: torch.Tensor) -> torch.Tensor:
        """Pixel coordinates -> ``grid_sample`` coordinates (align_corners=False)."""
        return torch.stack(
            [(2 * uv[..., 0] + 1) / self.width - 1, (2 * uv[..., 1] + 1) / self.height - 1], -1
        )
