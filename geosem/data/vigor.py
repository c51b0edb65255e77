"""VIGOR (and VIGOR-layout) loader: panorama <-> satellite tile, same-area / cross-area splits.

Layout (``root`` = the ``VIGOR`` folder)::

    <City>/panorama/<panoid>,<lat>,<lon>,.jpg
    <City>/satellite/satellite_<lat>_<lon>.png
    <label_root>/<City>/{same_area_balanced_train,same_area_balanced_test,pano_label_balanced}.txt
    (``splits__corrected``: the same names ending in ``__corrected.txt``)

A label line has 13 fields ``pano sat0 dr0 dc0 ... sat3 dr3 dc3``; the camera lies at
``vigor_offset_to_rowcol(dr, dc, N, ref)`` of an ``N``-pixel tile (offsets are in ``ref``-px units,
``data.tile_ref_px``: 640 for VIGOR).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from geosem.data.io import DataError, check_name, image_size, parse_lines
from geosem.data.sample import CrossViewDataset, SampleMeta
from geosem.geometry import SatelliteCanvas, mercator_mpp, roll_yaw_deg, vigor_offset_to_rowcol, wrap_deg

CITY_MPP_640 = {  # metres per pixel of a 640-px tile (Web-Mercator zoom 20 at each city)
    "NewYork": 0.113248,
    "Seattle": 0.100817,
    "SanFrancisco": 0.118141,
    "Chicago": 0.111262,
}
CROSS_TRAIN = ["NewYork", "Seattle"]
CROSS_TEST = ["SanFrancisco", "Chicago"]
REF_PX = 640  # the tile size the label offsets and CITY_MPP_640 refer to
CAM_HEIGHT_M = 2.5
N_FIELDS = 13


def parse_label_line(line: str, path, lineno: int) -> tuple[str, list[tuple[str, float, float]]]:
    """``pano sat0 dr0 dc0 ... sat3 dr3 dc3`` -> ``(pano, [(sat, dr, dc)] * 4)``."""
    fields = line.split()
    if len(fields) != N_FIELDS:
        raise DataError(
            f"{path}:{lineno}: expected {N_FIELDS} space-separated fields "
            f"(pano sat0 dr0 dc0 sat1 dr1 dc1 sat2 dr2 dc2 sat3 dr3 dc3), got {len(fields)}"
        )
    check_name(fields[0], path, lineno, "panorama")
    tiles = []
    for j in range(4):
        sat, dr, dc = fields[1 + 3 * j : 4 + 3 * j]
        check_name(sat, path, lineno, f"satellite tile {j}")
        try:
            off = float(dr), float(dc)
        except ValueError:
            msg = f"{path}:{lineno}: offsets of tile {j} must be numbers, got '{dr}' '{dc}'"
            raise DataError(msg) from None
        if not all(math.isfinite(v) for v in off):
            raise DataError(f"{path}:{lineno}: offsets of tile {j} must be finite, got '{dr}' '{dc}'")
        tiles.append((sat, off[0], off[1]))
    return fields[0], tiles


def read_label_file(path: Path, bad_lines: list[str] | None = None):
    """All label lines of ``path``; with ``bad_lines`` given, malformed lines are recorded there
    and skipped instead of raising."""
    return parse_lines(path, parse_label_line, "label file", bad_lines)


def tile_latlon(name: str) -> tuple[float, float]:
    """``satellite_<lat>_<lon>.png`` -> ``(lat, lon)``."""
    parts = Path(name).stem.split("_")
    try:
        return float(parts[1]), float(parts[2])
    except (IndexError, ValueError):
        raise DataError(f"tile name '{name}': expected satellite_<lat>_<lon>.png") from None


def pano_latlon(name: str) -> tuple[float, float]:
    """``<panoid>,<lat>,<lon>,.jpg`` -> ``(lat, lon)``."""
    parts = name.split(",")
    try:
        return float(parts[1]), float(parts[2])
    except (IndexError, ValueError):
        raise DataError(f"panorama name '{name}': expected <panoid>,<lat>,<lon>,.jpg") from None


def label_file(root: Path, label_root: str, city: str, stem: str) -> Path:
    """The label file ``stem`` of ``city``; corrected label roots use ``<stem>__corrected.txt``."""
    folder = root / label_root / city
    names = [f"{stem}__corrected.txt", f"{stem}.txt"] if "corrected" in label_root else [f"{stem}.txt"]
    for name in names:
        if (folder / name).is_file():
            return folder / name
    raise DataError(f"{folder}: label file not found; expected {' or '.join(names)}")


def find_cities(root: Path, label_root: str) -> list[str]:
    """Cities with a label folder under ``root/label_root``; checks the layout."""
    if not root.is_dir():
        raise DataError(f"dataset root {root} does not exist (data.root)")
    labels = root / label_root
    if not labels.is_dir():
        found = sorted(p.name for p in root.iterdir() if p.is_dir())
        raise DataError(
            f"dataset root {root}: expected the label folder {labels} (data.label_root='{label_root}'; "
            f"VIGOR uses splits, splits_new or splits__corrected); folders found: "
            f"{', '.join(found) or 'none'}"
        )
    return sorted(p.name for p in labels.iterdir() if p.is_dir())


def split_cities(cfg, split: str, known: list[str]) -> tuple[list[str], str]:
    """``(cities, label stem)`` of a split under ``cfg.area``."""
    is_test = split == "test"
    if cfg.area == "same":
        cities = list(cfg.cities) or known
        stem = "same_area_balanced_test" if is_test else "same_area_balanced_train"
    elif cfg.area == "cross":
        cities = list(cfg.test_cities or CROSS_TEST) if is_test else list(cfg.train_cities or CROSS_TRAIN)
        stem = "pano_label_balanced"
    else:
        raise ValueError(f"data.area must be 'same' or 'cross', got '{cfg.area}'")
    unknown = [c for c in cities if c not in known]
    if unknown:
        raise DataError(
            f"unknown cities {unknown} (data.cities / train_cities / test_cities); known: {', '.join(known)}"
        )
    return cities, stem


def val_split(n: int, fraction: float, seed: int, split: str) -> np.ndarray:
    """Indices of the ``train`` or ``val`` part of a training list: a seeded permutation,
    the first ``round(fraction * n)`` go to ``val``; both parts keep the file order."""
    perm = np.random.default_rng(seed).permutation(n)
    n_val = int(round(fraction * n))
    part = perm[:n_val] if split == "val" else perm[n_val:]
    return np.sort(part)


class VigorDataset(CrossViewDataset):
    """VIGOR panoramas and tiles; splits ``train`` / ``val`` (seeded 80/20 of the training
    list) / ``test``. ``positives_only=False`` adds each semi-positive as its own sample."""

    cam_height_m = CAM_HEIGHT_M
    mpp_table = CITY_MPP_640

    def __init__(self, cfg, split: str, need_targets=None):
        super().__init__(cfg, split, need_targets)
        if split not in ("train", "val", "test"):
            raise ValueError(f"unknown split '{split}'; known: train, val, test")
        self.known_cities = find_cities(self.root, cfg.label_root)
        self.cities, stem = split_cities(cfg, split, self.known_cities)
        self.items = self._index(stem)
        self._native: dict[str, int] = {}

    def _index(self, stem: str) -> list[tuple[str, str, str, float, float, int]]:
        lines = []
        for city in self.cities:
            for sub in ("panorama", "satellite"):
                if not (self.root / city / sub).is_dir():
                    raise DataError(f"dataset root {self.root}: expected folder {self.root / city / sub}")
            path = label_file(self.root, self.cfg.label_root, city, stem)
            bad = self.bad_lines if self.cfg.skip_bad_samples else None
            lines += [(city, pano, tiles) for pano, tiles in read_label_file(path, bad)]
        if self.split in ("train", "val"):
            keep = val_split(len(lines), float(self.cfg.val_fraction), int(self.cfg.val_seed), self.split)
            lines = [lines[k] for k in keep]
        n_tiles = 1 if self.cfg.positives_only else 4
        return [(c, p, *tiles[j], j) for c, p, tiles in lines for j in range(n_tiles)]

    def __len__(self) -> int:
        return len(self.items)

    def ref_px(self, native: int) -> int:
        """``data.tile_ref_px``: the tile size the offsets and zoom refer to (0: the native size)."""
        ref = int(self.cfg.tile_ref_px)
        if ref < 0:
            raise ValueError(f"data.tile_ref_px must be >= 0 (0 = the native tile size), got {ref}")
        return ref or int(native)

    def mpp_native(self, city: str, tile: str, native: int) -> float:
        """Metres per pixel of the native tile: ``mpp_override``, else the per-city table at
        ``tile_ref_px`` (``city_mpp`` overrides / extends it), else one zoom-``tile_zoom``
        Web-Mercator pixel at the tile latitude per reference pixel
        (``156543.03392 cos(lat) / 2^zoom``); the last two scaled by ``tile_ref_px / native``.
        The tile's metric width is therefore ``geosem.geometry.tile_extent_m(lat, zoom, ref)``
        whatever size it is stored at."""
        if self.cfg.mpp_override > 0:
            return float(self.cfg.mpp_override)
        ref = self.ref_px(native)
        table = {**self.mpp_table, **dict(self.cfg.city_mpp)}
        mpp_ref = table.get(city)
        if mpp_ref is None:
            mpp_ref = mercator_mpp(tile_latlon(tile)[0], int(self.cfg.tile_zoom))
        return float(mpp_ref) * ref / native

    def native_size(self, sat_rel: str) -> int:
        n = self._native.get(sat_rel)
        if n is None:
            h, w = image_size(self.root / sat_rel)
            if h != w:
                raise DataError(f"{self.root / sat_rel}: tile is {h}x{w}, expected a square tile")
            n = self._native[sat_rel] = h
        return n

    def describe(self, i: int, rng: np.random.Generator | None = None) -> SampleMeta:
        city, pano, tile, dr, dc, semi = self.items[i]
        sat_rel = f"{city}/satellite/{tile}"
        n = self.native_size(sat_rel)
        mpp = self.mpp_native(city, tile, n)
        row, col = vigor_offset_to_rowcol(dr, dc, n, self.ref_px(n))
        xy = SatelliteCanvas(n, n, mpp).to_metres(_t([float(row), float(col)]))
        k, yaw = 0, 0.0
        if self.cfg.orientation == "unknown":
            w = self.grd_hw[1]
            k = int((rng or self.rng(i)).integers(w))
            yaw = float(wrap_deg(roll_yaw_deg(k, w)))
        elif self.cfg.orientation != "known":
            raise ValueError(f"data.orientation must be 'known' or 'unknown', got '{self.cfg.orientation}'")
        sid = f"{city}/{pano.split(',')[0]}" + (f"#semi{semi}" if semi else "")
        return SampleMeta(
            sample_id=sid, city=city, grd_rel=f"{city}/panorama/{pano}", sat_rel=sat_rel,
            camera="equirect", cam_height_m=self.cam_height_m, sat_native_px=n, mpp_native=mpp,
            xy_m=(float(xy[0]), float(xy[1])), yaw_deg=yaw, roll_cols=k,
        )


def _t(v):
    import torch

    return torch.tensor(v, dtype=torch.float64)
