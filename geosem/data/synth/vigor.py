"""Synthetic cities written in VIGOR's layout (``<out>/VIGOR``; see ``docs/synthetic.md``).

Tile centres lie on a lattice of zoom-20 Web-Mercator pixels 320 px apart (tiles overlap by
half), so every panorama inside the lattice has one positive tile (the nearest centre, offsets
within +-160 px) and three semi-positives. Panoramas sit at integer zoom-20 pixels, so the
label offsets are exact integers; their file names carry lat/lon to 6 decimals like the real
data (about 1 px).
"""

from __future__ import annotations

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
ID_CHARS = "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789-_"


def tile_name(lat: float, lon: float) -> str:
    return f"satellite_{lat!r}_{lon!r}.png"


def lattice(mf: MercatorFrame, rows: int, cols: int) -> list[dict]:
    """Tile centres ``(i, j, row_px, col_px, name)``; ``i`` grows south, ``j`` east."""
    out = []
    for i in range(rows):
        for j in range(cols):
            r, c = mf.row0 + STEP_PX * i, mf.col0 + STEP_PX * j
            lat, lon = mf.xy_to_latlon(*mf.px_to_xy(r, c))
            out.append({"i": i, "j": j, "row": r, "col": c, "name": tile_name(lat, lon)})
    return out


def world_frame(mf: MercatorFrame, preset: Preset) -> WorldFrame:
    rows, cols = preset.lattice
    half, step, m = NATIVE / 2 * mf.mpp, STEP_PX * mf.mpp, preset.margin_m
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


def place_panos(world, mf: MercatorFrame, preset: Preset, rng: np.random.Generator) -> list[tuple]:
    """Integer zoom-20 pixels ``(row, col)`` on roads strictly inside the tile lattice."""
    rows, cols = preset.lattice
    found: list[tuple] = []
    for _ in range(400 * preset.panos_per_city):
        if len(found) == preset.panos_per_city:
            break
        r = mf.row0 + rng.integers(1, STEP_PX * (rows - 1))
        c = mf.col0 + rng.integers(1, STEP_PX * (cols - 1))
        x, y = mf.px_to_xy(r, c)
        if not on_road(world, x, y):
            continue
        if all((r - a) ** 2 + (c - b) ** 2 > (3.0 / mf.mpp) ** 2 for a, b in found):
            found.append((float(r), float(c)))
    if len(found) < preset.panos_per_city:
        raise RuntimeError(f"placed only {len(found)} of {preset.panos_per_city} panoramas")
    return found


def label_fields(r: float, c: float, tiles: list[dict], mf: MercatorFrame) -> list[str]:
    """``sat0 dr0 dc0 ... sat3 dr3 dc3``: the positive first, then the semi-positives by distance."""
    i0, j0 = int((r - mf.row0) // STEP_PX), int((c - mf.col0) // STEP_PX)
    near = [t for t in tiles if t["i"] in (i0, i0 + 1) and t["j"] in (j0, j0 + 1)]
    near.sort(key=lambda t: (r - t["row"]) ** 2 + (c - t["col"]) ** 2)
    out = []
    for t in near:
        out += [t["name"], f"{r - t['row']:.1f}", f"{t['col'] - c:.1f}"]  # row = 320 + dr, col = 320 - dc
    return out


def pano_id(rng: np.random.Generator) -> str:
    return "".join(ID_CHARS[k] for k in rng.integers(0, len(ID_CHARS), 22))


def write_city(out: Path, city_idx: int, name: str, preset: Preset, seed: int, sink: TargetSink, bar) -> dict:
    """Render and write one city; returns its label lines."""
    style = STYLES[name]
    mf = MercatorFrame.at(style.lat, style.lon, ZOOM)
    world = build_world(style, world_frame(mf, preset), np.random.default_rng([seed, city_idx, 0]))
    tiles = lattice(mf, *preset.lattice)
    mpp_tile = mf.mpp * NATIVE / preset.tile_px
    rng = np.random.default_rng([seed, city_idx, 1])
    for t in tiles:
        tile = render_tile(world, mf.px_to_xy(t["row"], t["col"]), preset.tile_px, mpp_tile, rng)
        rel = f"{name}/satellite/{t['name']}"
        write_image(out / rel, tile["rgb"])
        sink.put(rel, tile_targets(tile))
        bar.update(1)
    lines = []
    for r, c in place_panos(world, mf, preset, np.random.default_rng([seed, city_idx, 2])):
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
        lines.append(" ".join([fname] + label_fields(r, c, tiles, mf)))
        bar.update(1)
    return {"tiles": [t["name"] for t in tiles], "lines": lines, "mpp_tile": mpp_tile}


def write_labels(root: Path, name: str, city: dict, rng: np.random.Generator) -> None:
    d = root / LABEL_ROOT / name
    d.mkdir(parents=True, exist_ok=True)
    lines = city["lines"]
    order = rng.permutation(len(lines))
    half = len(lines) // 2
    train = [lines[k] for k in sorted(order[:half])]
    test = [lines[k] for k in sorted(order[half:])]
    files = {
        "satellite_list.txt": city["tiles"],
        "same_area_balanced_train__corrected.txt": train,
        "same_area_balanced_test__corrected.txt": test,
        "pano_label_balanced__corrected.txt": lines,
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
