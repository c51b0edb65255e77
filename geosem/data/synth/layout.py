"""City layout painted into rasters: a street grid, lots with buildings, parks and trees.

Buildings and trees are partly drawn from a small per-city catalogue so that identical
designs recur at different places (deliberate look-alikes).
"""

from __future__ import annotations

import numpy as np

from geosem.data.synth.noise import value_noise
from geosem.data.synth.presets import CityStyle

PAVED, BUILDING, VEGETATION, OTHER = 0, 1, 2, 3
CATALOGUE = 5  # building designs per city that recur
TREE_DESIGNS = 3
MARKING_RGB = np.array([0.85, 0.85, 0.80], np.float32)


def _streets(lo: float, hi: float, style: CityStyle, rng: np.random.Generator) -> list[tuple[float, float]]:
    """Street centre lines ``(centre, road width)`` across ``[lo, hi]``."""
    out, c = [], lo - rng.uniform(0, style.block_m[1])
    while c < hi + style.block_m[1]:
        w = rng.uniform(*style.road_m)
        out.append((c, w))
        c += w + 2 * style.sidewalk_m + rng.uniform(*style.block_m)
    return out


def _zones(coord: np.ndarray, streets, sw: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-coordinate road mask, sidewalk mask and signed offset from the nearest centre line."""
    road = np.zeros(coord.shape, bool)
    side = np.zeros(coord.shape, bool)
    off = np.full(coord.shape, 1e9)
    for c, w in streets:
        d = coord - c
        road |= np.abs(d) < w / 2
        side |= (np.abs(d) >= w / 2) & (np.abs(d) < w / 2 + sw)
        off = np.where(np.abs(d) < np.abs(off), d, off)
    return road, side & ~road, off


def _intervals(streets, sw: float) -> list[tuple[float, float]]:
    """Block extents between consecutive streets' outer sidewalk edges."""
    edges = [(c - w / 2 - sw, c + w / 2 + sw) for c, w in streets]
    return [(a[1], b[0]) for a, b in zip(edges[:-1], edges[1:]) if b[0] - a[1] > 4.0]


class Painter:
    """Rectangles and disks in metres painted into the raster layers."""

    def __init__(self, frame, style: CityStyle, rng: np.random.Generator):
        self.f, self.style, self.rng = frame, style, rng
        self.xs, self.ys = frame.centres()
        shape = (frame.ny, frame.nx)
        self.height = np.zeros(shape, np.float32)
        self.cls = np.full(shape, OTHER, np.uint8)
        self.albedo = np.zeros(shape + (3,), np.float32)
        self.albedo[:] = style.bare_rgb
        self.design = np.full(shape, -1, np.int16)
        self.road: np.ndarray | None = None  # drivable road, kept free of tree canopies

    def window(self, x0, x1, y0, y1) -> tuple[slice, slice]:
        c0, c1 = np.searchsorted(self.xs, [x0, x1])
        r0, r1 = np.searchsorted(-self.ys, [-y1, -y0])
        return slice(r0, r1), slice(c0, c1)

    def rect(self, x0, x1, y0, y1, cls, rgb, height=0.0, design=-1) -> None:
        sl = self.window(x0, x1, y0, y1)
        self.cls[sl], self.albedo[sl], self.height[sl], self.design[sl] = cls, rgb, height, design

    def tree(self, x, y, radius, height, rgb) -> None:
        sl = self.window(x - radius, x + radius, y - radius, y + radius)
        dx, dy = self.xs[sl[1]][None, :] - x, self.ys[sl[0]][:, None] - y
        q = 1.0 - (dx * dx + dy * dy) / radius**2
        m = q > 0
        h = 0.45 * height + 0.55 * height * np.sqrt(np.clip(q, 0, 1))
        m &= h > self.height[sl]
        if self.road is not None:
            m &= ~self.road[sl]
        self.height[sl][m], self.cls[sl][m], self.design[sl][m] = h[m], VEGETATION, -1
        self.albedo[sl][m] = (
            np.asarray(rgb, np.float32) * (0.75 + 0.25 * np.sqrt(np.clip(q[m], 0, 1)))[:, None]
        )


def _facade_tables(style: CityStyle, rng: np.random.Generator) -> dict[str, list]:
    return {"rgb": [], "window": [], "floor_h": [], "bay_w": [], "roof": [], "height": [], "box": []}


def _new_design(tab: dict, style: CityStyle, rng: np.random.Generator) -> int:
    pick = rng.integers
    tab["rgb"].append(np.array(style.facades[pick(len(style.facades))]) * rng.uniform(0.85, 1.15))
    tab["window"].append(np.array([0.20, 0.26, 0.34]) * rng.uniform(0.6, 1.6))
    tab["floor_h"].append(rng.uniform(2.8, 4.0))
    tab["bay_w"].append(rng.uniform(1.8, 4.0))
    tab["roof"].append(np.array(style.roofs[pick(len(style.roofs))]) * rng.uniform(0.85, 1.15))
    tab["height"].append(rng.uniform(*style.height_m))
    tab["box"].append(bool(rng.random() < 0.5))
    return len(tab["rgb"]) - 1


def _building(p: Painter, tab, lot, design: int) -> None:
    x0, x1, y0, y1 = lot
    rng = p.rng
    sx, sy = rng.uniform(0.5, 2.5, 2)
    bx0, bx1, by0, by1 = x0 + sx, x1 - rng.uniform(0.5, 2.5), y0 + sy, y1 - rng.uniform(0.5, 2.5)
    setback_rgb = p.style.grass_rgb if rng.random() < 0.5 else p.style.sidewalk_rgb
    p.rect(x0, x1, y0, y1, VEGETATION if setback_rgb is p.style.grass_rgb else PAVED, setback_rgb)
    h, roof = tab["height"][design], tab["roof"][design]
    p.rect(bx0, bx1, by0, by1, BUILDING, roof, h, design)
    if tab["box"][design] and bx1 - bx0 > 8 and by1 - by0 > 8:  # rooftop plant room
        cx, cy = (bx0 + bx1) / 2, (by0 + by1) / 2
        p.rect(cx - 2, cx + 2, cy - 1.5, cy + 1.5, BUILDING, roof * 0.7, h + 2.5, design)


def _park(p: Painter, lot, trees) -> None:
    x0, x1, y0, y1 = lot
    p.rect(x0, x1, y0, y1, VEGETATION, p.style.grass_rgb)
    n = int((x1 - x0) * (y1 - y0) / 60) + 1
    for _ in range(n):
        r, h, rgb = trees[p.rng.integers(len(trees))]
        r = min(r, (x1 - x0) / 2, (y1 - y0) / 2)
        p.tree(p.rng.uniform(x0 + r, x1 - r), p.rng.uniform(y0 + r, y1 - r), r, h, rgb)


def _lots(block, style: CityStyle, rng) -> list[tuple[float, float, float, float]]:
    """Split a block into lots along its longer side (two rows of lots when deep)."""
    x0, x1, y0, y1 = block
    along_x = (x1 - x0) >= (y1 - y0)
    a0, a1, b0, b1 = (x0, x1, y0, y1) if along_x else (y0, y1, x0, x1)
    rows = [(b0, b1)] if b1 - b0 < 30 else [(b0, (b0 + b1) / 2), ((b0 + b1) / 2, b1)]
    lots = []
    for r0, r1 in rows:
        a = a0
        while a < a1 - 4:
            e = min(a1, a + rng.uniform(*style.lot_m))
            e = a1 if a1 - e < style.lot_m[0] / 2 else e
            lots.append((a, e, r0, r1) if along_x else (r0, r1, a, e))
            a = e
    return lots


def _street_trees(p: Painter, streets_x, streets_y, trees) -> None:
    st = p.style
    if st.street_tree_every_m <= 0:
        return
    for streets, vertical in ((streets_x, True), (streets_y, False)):
        for c, w in streets:
            for side in (-1, 1):
                off = c + side * (w / 2 + st.sidewalk_m / 2)
                lo = p.f.y_max - p.f.ny * p.f.res if vertical else p.f.x_min
                hi = p.f.y_max if vertical else p.f.x_min + p.f.nx * p.f.res
                t = lo + p.rng.uniform(0, st.street_tree_every_m)
                while t < hi:
                    if p.rng.random() < 0.7:
                        r, h, rgb = trees[p.rng.integers(len(trees))]
                        r = min(r, 2.2)
                        x, y = (off, t) if vertical else (t, off)
                        iy, ix, inside = p.f.index(np.array([x]), np.array([y]))
                        if inside[0] and p.cls[iy[0], ix[0]] == PAVED and not p.road[iy[0], ix[0]]:
                            p.tree(x, y, r, h, rgb)
                    t += st.street_tree_every_m * p.rng.uniform(0.8, 1.2)


def _paint_streets(p: Painter, streets_x, streets_y) -> None:
    st = p.style
    road_c, side_c, off_c = _zones(p.xs, streets_x, st.sidewalk_m)
    road_r, side_r, off_r = _zones(p.ys, streets_y, st.sidewalk_m)
    road = road_c[None, :] | road_r[:, None]
    side = (side_c[None, :] | side_r[:, None]) & ~road
    p.road = road
    p.cls[road | side] = PAVED
    p.albedo[side] = st.sidewalk_rgb
    p.height[side] = 0.12
    p.albedo[road] = st.road_rgb
    # dashed centre lines away from crossings, zebra stripes at the crossings
    cross = road_c[None, :] & road_r[:, None]
    dash_v = (np.abs(off_c)[None, :] < 0.12) & (np.mod(p.ys, 6.0)[:, None] < 3.0) & ~road_r[:, None]
    dash_h = (np.abs(off_r)[:, None] < 0.12) & (np.mod(p.xs, 6.0)[None, :] < 3.0) & ~road_c[None, :]
    zebra_v = road_c[None, :] & side_r[:, None] & (np.mod(p.xs, 1.2)[None, :] < 0.6)
    zebra_h = road_r[:, None] & side_c[None, :] & (np.mod(p.ys, 1.2)[:, None] < 0.6)
    p.albedo[(dash_v | dash_h | zebra_v | zebra_h) & road & ~cross] = MARKING_RGB


def paint_city(style: CityStyle, frame, rng: np.random.Generator) -> dict:
    """All raster layers of one city (see :class:`geosem.data.synth.world.World`)."""
    p = Painter(frame, style, rng)
    x_lo, y_hi = frame.x_min, frame.y_max
    x_hi, y_lo = x_lo + frame.nx * frame.res, y_hi - frame.ny * frame.res
    streets_x, streets_y = _streets(x_lo, x_hi, style, rng), _streets(y_lo, y_hi, style, rng)
    tab = _facade_tables(style, rng)
    for _ in range(CATALOGUE):
        _new_design(tab, style, rng)
    trees = [
        (rng.uniform(1.8, 3.5), rng.uniform(5, 11), np.array(style.tree_rgb) * rng.uniform(0.8, 1.2))
        for _ in range(TREE_DESIGNS)
    ]
    for bx in _intervals(streets_x, style.sidewalk_m):
        for by in _intervals(streets_y, style.sidewalk_m):
            for lot in _lots((bx[0], bx[1], by[0], by[1]), style, rng):
                u = rng.random()
                if u < style.p_building:
                    rep = rng.random() < style.p_repeat
                    d = int(rng.integers(CATALOGUE)) if rep else _new_design(tab, style, rng)
                    _building(p, tab, lot, d)
                elif rng.random() < style.p_park:
                    _park(p, lot, trees)
    _paint_streets(p, streets_x, streets_y)
    _street_trees(p, streets_x, streets_y, trees)
    shape = (frame.ny, frame.nx)
    res = frame.res
    tex = 0.10 * value_noise(shape, 0.5 / res, rng) + 0.06 * value_noise(shape, 6.0 / res, rng)
    tex += np.where(p.cls == VEGETATION, 0.18, 0.015) * value_noise(shape, 1.0, rng)
    p.albedo = np.clip(p.albedo * (1.0 + tex[..., None]), 0.0, 1.0).astype(np.float32)
    facades = {k: np.asarray(v, np.float32) for k, v in tab.items()}
    return {
        "height": p.height,
        "cls": p.cls,
        "albedo": p.albedo,
        "design": p.design,
        "road": p.road,
        "facades": facades,
        "streets": (streets_x, streets_y),
    }
