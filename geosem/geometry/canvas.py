"""Satellite tile canvas: continuous pixel ``(row, col)`` <-> satellite-frame metres.

Also Web-Mercator helpers used to check real VIGOR / KITTI tiles and to write the synthetic
data set with consistent lat/lon.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

EARTH_CIRCUMFERENCE_PX_Z0 = 256.0  # Web-Mercator world width in pixels at zoom 0
MPP_EQUATOR_Z0 = 156543.03392  # metres per pixel at the equator, zoom 0 (256-px tiles)
VIGOR_NATIVE_SIZE = 640


def wrap_deg(a):
    """Wrap degrees to ``[-180, 180)`` (floats or numpy arrays)."""
    return (np.asarray(a, dtype=np.float64) + 180.0) % 360.0 - 180.0


def mercator_mpp(lat_deg: float, zoom: int, scale: float = 1.0) -> float:
    """Metres per pixel of a Web-Mercator tile at ``lat_deg`` and ``zoom``.

    ``scale`` > 1 for tiles rendered at a higher pixel density (KITTI's satmap uses 2).
    """
    return MPP_EQUATOR_Z0 * math.cos(math.radians(lat_deg)) / (2.0**zoom) / scale


def latlon_to_world_px(lat_deg, lon_deg, zoom: int):
    """Global Web-Mercator pixel ``(row, col)`` (float64) of lat/lon at ``zoom``."""
    lat = np.radians(np.asarray(lat_deg, dtype=np.float64))
    n = EARTH_CIRCUMFERENCE_PX_Z0 * 2.0**zoom
    col = (np.asarray(lon_deg, dtype=np.float64) + 180.0) / 360.0 * n
    row = (1.0 - np.log(np.tan(lat) + 1.0 / np.cos(lat)) / math.pi) / 2.0 * n
    return row, col


def world_px_to_latlon(row, col, zoom: int):
    """Inverse of :func:`latlon_to_world_px`."""
    n = EARTH_CIRCUMFERENCE_PX_Z0 * 2.0**zoom
    lon = np.asarray(col, dtype=np.float64) / n * 360.0 - 180.0
    lat = np.degrees(np.arctan(np.sinh(math.pi * (1.0 - 2.0 * np.asarray(row, np.float64) / n))))
    return lat, lon


def vigor_offset_to_rowcol(dr, dc, size: int = VIGOR_NATIVE_SIZE, ref: int = VIGOR_NATIVE_SIZE):
    """VIGOR label offsets (in ``ref``-pixel units: 640 for VIGOR) -> camera pixel ``(row, col)``
    on a ``size``-pixel tile: ``row = (ref / 2 + dr) size / ref``, ``col = (ref / 2 - dc) size / ref``."""
    s = size / ref
    return (ref / 2 + np.asarray(dr, np.float64)) * s, (ref / 2 - np.asarray(dc, np.float64)) * s


def tile_extent_m(lat_deg: float, zoom: int, ref_px: int) -> float:
    """Ground width (m) of a square Web-Mercator tile of ``ref_px`` zoom-``zoom`` pixels at
    ``lat_deg``: ``ref_px * 156543.03392 cos(lat) / 2^zoom`` (VIGOR 640 px at zoom 20: ~72 m;
    DReSS 224 px at zoom 18: 83 m in London to 123 m in Rio)."""
    return float(ref_px) * mercator_mpp(lat_deg, zoom)


def rowcol_to_vigor_offset(row, col, size: int = VIGOR_NATIVE_SIZE):
    """Inverse of :func:`vigor_offset_to_rowcol`."""
    s = VIGOR_NATIVE_SIZE / size
    return np.asarray(row, np.float64) * s - VIGOR_NATIVE_SIZE / 2, VIGOR_NATIVE_SIZE / 2 - (
        np.asarray(col, np.float64) * s
    )


@dataclass(frozen=True)
class SatelliteCanvas:
    """A north-up satellite tile of ``height`` x ``width`` pixels at ``mpp`` metres per pixel."""

    height: int
    width: int
    mpp: float

    @property
    def extent_m(self) -> tuple[float, float]:
        """Tile size in metres ``(width_m, height_m)``."""
        return self.width * self.mpp, self.height * self.mpp

    def resized(self, height: int, width: int | None = None) -> SatelliteCanvas:
        """Same ground area at another pixel size (metres-per-pixel scales accordingly)."""
        width = height if width is None else width
        if abs(self.height / height - self.width / width) > 1e-9:
            raise ValueError(
                f"resizing {self.height}x{self.width} to {height}x{width} changes the aspect ratio"
            )
        return SatelliteCanvas(height, width, self.mpp * self.width / width)

    def to_metres(self, rowcol: torch.Tensor) -> torch.Tensor:
        """``[..., 2]`` continuous ``(row, col)`` -> ``[..., 2]`` satellite ``(east, north)``."""
        east = (rowcol[..., 1] - self.width / 2) * self.mpp
        north = -(rowcol[..., 0] - self.height / 2) * self.mpp
        return torch.stack([east, north], dim=-1)

    def to_pixels(self, xy_sat: torch.Tensor) -> torch.Tensor:
        """``[..., 2]`` satellite ``(east, north)`` metres -> continuous ``(row, col)``."""
        row = self.height / 2 - xy_sat[..., 1] / self.mpp
        col = self.width / 2 + xy_sat[..., 0] / self.mpp
        return torch.stack([row, col], dim=-1)

    def to_normalised(self, xy_sat: torch.Tensor) -> torch.Tensor:
        """Satellite metres -> ``grid_sample`` coordinates ``(x_n, y_n)`` (align_corners=False)."""
        rc = self.to_pixels(xy_sat)
        return torch.stack([2 * rc[..., 1] / self.width - 1, 2 * rc[..., 0] / self.height - 1], -1)

    def cell_centres_m(self, n: int) -> torch.Tensor:
        """Metric ``(east, north)`` of the centres of an ``n x n`` feature grid: ``[n, n, 2]``.

        The feature map resized to ``n x n`` covers the whole tile; cell ``(r, c)`` has its
        centre at pixel ``((r + 0.5) H / n, (c + 0.5) W / n)``.
        """
        r = (torch.arange(n, dtype=torch.float32) + 0.5) * self.height / n
        c = (torch.arange(n, dtype=torch.float32) + 0.5) * self.width / n
        rc = torch.stack(torch.meshgrid(r, c, indexing="ij"), dim=-1)
        return self.to_metres(rc)

    def metres_to_cell(self, xy_sat: torch.Tensor, n: int) -> torch.Tensor:
        """Satellite metres -> continuous ``(row, col)`` cell coordinates of an ``n x n`` grid
        whose integer values are cell centres."""
        rc = self.to_pixels(xy_sat)
        return torch.stack(
            [rc[..., 0] * n / self.height - 0.5, rc[..., 1] * n / self.width - 0.5], dim=-1
        )


# --- KITTI ----------------------------------------------------------------------------------

KITTI_CAM_FROM_GPS_RF = (0.26, 1.08)  # left colour camera relative to the GPS/IMU: (right, forward) m


def yaw_from_enu_heading(heading_rad):
    """KITTI oxts heading (field 5: radians, 0 = east, counter-clockwise) -> compass yaw in
    degrees (0 = north, clockwise), ``[-180, 180)``."""
    return wrap_deg(90.0 - np.degrees(heading_rad))


def enu_heading_from_yaw(yaw_deg):
    """Compass yaw (degrees) -> KITTI oxts heading (radians, 0 = east, CCW), ``[-pi, pi)``."""
    return (np.pi / 2 - np.radians(yaw_deg) + np.pi) % (2 * np.pi) - np.pi
