"""Synthetic cities written in VIGOR's layout (``<out>/VIGOR``; see ``docs/synthetic.md``).

Tile centres lie on a lattice of zoom-20 Web-Mercator pixels 320 px apart (tiles overlap by
half), so every panorama inside the lattice has one positive tile (the nearest centre, offsets
within +-160 px) and three semi-positives. Panoramas sit at integer zoom-20 pixels, so the
label offsets are exact integers; their file names carry lat/lon to 6 decimals like the real
data (about 1 px).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geosem.data.synth.common import MercatorFrame, TargetSink, ground_targets, tile_targets, write_image
from geosem.data.synth.presets import STYLES, Preset
from geosem.data.synth.render import pano_rays, render_ground, render_tile
from geosem.data.synth.world import WorldFrame, build_world

ZOOM = 20
STEP_PX = 320  # tile-centre spacing at zoom 20
NATIVE = 640  # a real VIGOR tile's pixels; a synthetic tile covers the same ground
CAM_HEIGHT_M = 2.5
LABEL_ROOT = "splits__corrected"


@dataclass(frozen=True)
class Layout:
    """A VIGOR-layout set's tile geometry and label files: ``native`` reference pixels of
    Web-Mercator ``zoom`` per tile (a synthetic tile covers that ground at any size), centres
    ``native / 2`` apart, label offsets in reference pixels, label files
    ``<label_root>/<City>/<stem><suffix>.txt``."""

    zoom: int = ZOOM
    native: int = NATIVE
    label_root: str = LABEL_ROOT
    suffix: str = "__corrected"

    @property
    def step_px(self) -> int:
        return self.native // 2


VIGOR_LAYOUT = Layout()
ID_CHARS = "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789-_"


def tile_name(lat: float, lon: float) -> str:
    return f"satellite_{lat!r}_{lon!r}.png"


def lattice(mf: MercatorFrame, rows: int, cols: int, lay: Layout = VIGOR_LAYOUT) -> list[dict]:
    """Tile centres ``(i, j, row_px, col_px, name)``; ``i`` grows south, ``j`` east."""
    out = []
    for i in range(rows):
        for j in range(cols):
            r, c = mf.row0 + lay.step_px * i, mf.col0 + lay.step_px * j
            lat, lon = mf.xy_to_latlon(*mf.px_to_xy(r, c))
            out.append({"i": i, "j": j, "row": r, "col": c, "name": tile_name(lat, lon)})
    return out


def world_frame(mf: MercatorFrame, preset: Preset, grid: tuple[int, int] | None = None,
                lay: Layout = VIGOR_LAYOUT) -> WorldFrame:
    rows, cols = grid or preset.lattice
    half, step, m = lay.native / 2 * mf.mpp, lay.step_px * mf.mpp, preset.margin_m
    return WorldFrame.covering(
        -half - m, (cols - 1) * step + half + m, -(rows - 1) * step - half - m, half + m, preset.world_res_m
    )


def on_road(world, x: float, y: float, clearance_m: float = 1.0) -> bool:
    """True when every cell within ``clearance_m`` of ``(x, y)`` is drivable road."""
    k = int(np.ceil(clearance_m / world.frame.res))
    iy, ix, inside = world.frame.index(np.array([x]), np.array([y]))
    if not inside[0]:
        return False
    win = world.road[max(iy[0] - k, 0) : iy[0] + k + 1, max(ix[0] - k, 0) : ix[0] + k + 1]
    return win.size == (2 * k + 1) ** 2 and bool(win.all())


def place_panos(world, mf: MercatorFrame, preset: Preset, rng: np.random.Generator,
                grid: tuple[int, int] | None = None, n: int | None = None,
                lay: Layout = VIGOR_LAYOUT) -> list[tuple]:
    """Integer zoom-``lay.zoom`` pixels ``(row, col)`` on roads strictly inside the tile lattice."""
    rows, cols = grid or preset.lattice
    n = preset.panos_per_city if n is None else n
    found: list[tuple] = []
    for _ in range(400 * n):
        if len(found) == n:
            break
        r = mf.row0 + rng.integers(1, lay.step_px * (rows - 1))
        c = mf.col0 + rng.integers(1, lay.step_px * (cols - 1))
        x, y = mf.px_to_xy(r, c)
        if not on_road(world, x, y):
            continue
        if all((r - a) ** 2 + (c - b) ** 2 > (3.0 / mf.mpp) ** 2 for a, b in found):
            found.append((float(r), float(c)))
    if len(found) < n:
        raise RuntimeError(f"placed only {len(found)} of {n} panoramas")
    return found


def label_fields(r: float, c: float, tiles: list[dict], mf: MercatorFrame,
                 lay: Layout = VIGOR_LAYOUT) -> list[str]:
    """``sat0 dr0 dc0 ... sat3 dr3 dc3``: the positive first, then the semi-positives by distance."""
    i0, j0 = int((r - mf.row0) // lay.step_px), int((c - mf.col0) // lay.step_px)
    near = [t for t in tiles if t["i"] in (i0, i0 + 1) and t["j"] in (j0, j0 + 1)]
    near.sort(key=lambda t: (r - t["row"]) ** 2 + (c - t["col"]) ** 2)
    out = []
    for t in near:
        out += [t["name"], f"{r - t['row']:.1f}", f"{t['col'] - c:.1f}"]  # row = 320 + dr, col = 320 - dc
    return out


def pano_id(rng: np.random.Generator) -> str:
    return "".join(ID_CHARS[k] for k in rng.integers(0, len(ID_CHARS), 22))


def write_city(out: Path, city_idx: int, name: str, preset: Preset, seed: int, sink: TargetSink, bar,
               style=None, grid: tuple[int, int] | None = None, n_panos: int | None = None,
               lay: Layout = VIGOR_LAYOUT) -> dict:
    """Render and write one city (``style``: default ``STYLES[name]``); returns its label lines."""
    style = style or STYLES[name]
    grid = grid or preset.lattice
    mf = MercatorFrame.at(style.lat, style.lon, lay.zoom)
    world = build_world(style, world_frame(mf, preset, grid, lay), np.random.default_rng([seed, city_idx, 0]))
    tiles = lattice(mf, *grid, lay)
    mpp_tile = mf.mpp * lay.native / preset.tile_px
    rng = np.random.default_rng([seed, city_idx, 1])
    for t in tiles:
        tile = render_tile(world, mf.px_to_xy(t["row"], t["col"]), preset.tile_px, mpp_tile, rng)
        rel = f"{name}/satellite/{t['name']}"
        write_image(out / rel, tile["rgb"])
        sink.put(rel, tile_targets(tile))
        bar.update(1)
    lines = []
    spots = place_panos(world, mf, preset, np.random.default_rng([seed, city_idx, 2]), grid, n_panos, lay)
    for r, c in spots:
        lat, lon = mf.xy_to_latlon(*mf.px_to_xy(r, c))
        fname = f"{pano_id(rng)},{lat:.6f},{lon:.6f},.jpg"
        rgb, hits = render_ground(
            world,
            mf.px_to_xy(r, c),
            CAM_HEIGHT_M,
            pano_rays,
            preset.pano_hw,
            preset.supersample,
            preset.max_range_m,
            rng,
        )
        rel = f"{name}/panorama/{fname}"
        write_image(out / rel, rgb)
        sink.put(rel, ground_targets(hits))
        lines.append(" ".join([fname] + label_fields(r, c, tiles, mf, lay)))
        bar.update(1)
    return {"tiles": [t["name"] for t in tiles], "lines": lines, "mpp_tile": mpp_tile}


def write_labels(root: Path, name: str, city: dict, rng: np.random.Generator,
                 lay: Layout = VIGOR_LAYOUT) -> None:
    d = root / lay.label_root / name
    d.mkdir(parents=True, exist_ok=True)
    lines = city["lines"]
    order = rng.permutation(len(lines))
    half = len(lines) // 2
    train = [lines[k] for k in sorted(order[:half])]
    test = [lines[k] for k in sorted(order[half:])]
    x = lay.suffix
    files = {
        "satellite_list.txt": city["tiles"],
        f"same_area_balanced_train{x}.txt": train,
        f"same_area_balanced_test{x}.txt": test,
        f"pano_label_balanced{x}.txt": lines,
    }
    for fname, rows in files.items():
        (d / fname).write_text("".join(r + "\n" for r in rows), encoding="utf-8")


def n_items(preset: Preset) -> int:
    return len(preset.vigor_cities) * (preset.lattice[0] * preset.lattice[1] + preset.panos_per_city)


def write_vigor(out: Path, preset: Preset, seed: int, bar) -> dict:
    """Write ``<out>/VIGOR``; returns counts and sizes for ``synth_info.json``."""
    root = out / "VIGOR"
    sink = TargetSink(root / "targets", preset.name, seed)
    info = {"cities": {}}
    for k, name in enumerate(preset.vigor_cities):
        city = write_city(root, k, name, preset, seed, sink, bar)
        write_labels(root, name, city, np.random.default_rng([seed, k, 3]))
        info["cities"][name] = {
            "tiles": len(city["tiles"]),
            "panoramas": len(city["lines"]),
            "sat_mpp": city["mpp_tile"],
            "sat_mpp_640": city["mpp_tile"] * preset.tile_px / NATIVE,
        }
    sink.close()
    info.update(pano_hw=list(preset.pano_hw), tile_px=preset.tile_px, cam_height_m=CAM_HEIGHT_M)
    return info
