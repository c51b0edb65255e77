"""The 2.5-D city world: a raster of surface height, class, top albedo and facade design.

Metric city frame: ``x`` east, ``y`` north, metres, origin at the first tile centre of the
city's lattice. Raster cell ``(iy, ix)`` covers ``x in [x_min + ix res, x_min + (ix + 1) res)``
and ``y in (y_max - (iy + 1) res, y_max - iy res]`` (rows grow south, like a satellite tile).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geosem.data.synth.layout import paint_city
from geosem.data.synth.presets import CityStyle

PAVED, BUILDING, VEGETATION, OTHER = 0, 1, 2, 3
SKY = 255  # ground pixels that meet no surface
N_CLASSES = 3  # soft targets carry paved, building, vegetation; "other" and sky get no mass
NO_SURFACE = -1.0e6  # height outside the raster: never hit


@dataclass(frozen=True)
class WorldFrame:
    x_min: float
    y_max: float
    res: float
    ny: int
    nx: int

    @classmethod
    def covering(cls, x_min: float, x_max: float, y_min: float, y_max: float, res: float) -> WorldFrame:
        return cls(
            x_min, y_max, res, int(np.ceil((y_max - y_min) / res)), int(np.ceil((x_max - x_min) / res))
        )

    def index(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Metres -> integer cell ``(iy, ix)`` (clipped) and an inside mask."""
        ix = np.floor((x - self.x_min) / self.res).astype(np.int64)
        iy = np.floor((self.y_max - y) / self.res).astype(np.int64)
        inside = (ix >= 0) & (ix < self.nx) & (iy >= 0) & (iy < self.ny)
        return np.clip(iy, 0, self.ny - 1), np.clip(ix, 0, self.nx - 1), inside

    def continuous(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Metres -> continuous raster ``(row, col)`` with cell centres at ``i + 0.5``."""
        return (self.y_max - y) / self.res, (x - self.x_min) / self.res

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """Cell-centre coordinates: ``x [nx]`` and ``y [ny]``."""
        xs = self.x_min + (np.arange(self.nx) + 0.5) * self.res
        ys = self.y_max - (np.arange(self.ny) + 0.5) * self.res
        return xs, ys


@dataclass
class World:
    frame: WorldFrame
    style: CityStyle
    height: np.ndarray  # float32 [ny, nx], metres above the road
    cls: np.ndarray  # uint8 [ny, nx]: PAVED / BUILDING / VEGETATION / OTHER
    albedo: np.ndarray  # float32 [ny, nx, 3] top-surface colour
    design: np.ndarray  # int16 [ny, nx] facade design of building cells (-1 elsewhere)
    road: np.ndarray  # bool [ny, nx] drivable road (camera positions)
    facades: dict  # design tables: rgb [D, 3], window [D, 3], floor_h [D], bay_w [D]
    streets: tuple  # (streets_x, streets_y): lists of (centre line, road width) in metres
    lit: np.ndarray  # float32 [ny, nx, 3] albedo x sun shading x shadows (top surfaces)
    sun: np.ndarray  # float64 [3] unit vector towards the sun (east, north, up)


def sun_vector(style: CityStyle) -> np.ndarray:
    az, el = np.radians(style.sun_az_deg), np.radians(style.sun_elev_deg)
    return np.array([np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)])


def shadow_mask(height: np.ndarray, res: float, sun: np.ndarray) -> np.ndarray:
    """``[ny, nx]`` bool: True where the sun is hidden by a higher cell (marched in raster steps)."""
    tan_el = sun[2] / np.hypot(sun[0], sun[1])
    reach = float(max(height.max(), 0.0)) / tan_el
    step = res
    shadow = np.zeros(height.shape, bool)
    dx, dy = sun[0] / np.hypot(sun[0], sun[1]), sun[1] / np.hypot(sun[0], sun[1])
    pad = int(np.ceil(reach / res)) + 1
    hp = np.pad(height, pad, mode="constant", constant_values=0.0)
    ny, nx = height.shape
    for k in range(1, int(reach / step) + 1):
        s = k * step
        ox, oy = int(round(s * dx / res)), int(round(-s * dy / res))  # rows grow south
        shifted = hp[pad + oy : pad + oy + ny, pad + ox : pad + ox + nx]
        shadow |= shifted > height + s * tan_el + 0.05
    return shadow


def shade_top(height: np.ndarray, albedo: np.ndarray, res: float, sun: np.ndarray) -> np.ndarray:
    """Lambert shading of top surfaces (normals from the height gradient) with cast shadows."""
    gy, gx = np.gradient(height.astype(np.float32), res)  # gy along rows (south)
    gx, gy = np.clip(gx, -3, 3), np.clip(gy, -3, 3)  # facade edges are not slopes
    n = np.stack([-gx, gy, np.ones_like(gx)], -1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    lambert = np.clip(n @ sun.astype(np.float32), 0.0, 1.0)
    lit = 0.45 + 0.55 * lambert * (~shadow_mask(height, res, sun))
    return (albedo * lit[..., None]).astype(np.float32)


def build_world(style: CityStyle, frame: WorldFrame, rng: np.random.Generator) -> World:
    """Lay out streets, lots, buildings and trees, then precompute the lit top surfaces."""
    layers = paint_city(style, frame, rng)
    sun = sun_vector(style)
    lit = shade_top(layers["height"], layers["albedo"], frame.res, sun)
    return World(frame=frame, style=style, lit=lit, sun=sun, **layers)
