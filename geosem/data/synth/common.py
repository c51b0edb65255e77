"""Shared pieces of the synthetic writers: Web-Mercator city frames, image and target output."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from geosem.data import targets as T
from geosem.data.synth.presets import SYNTH_VERSION
from geosem.data.synth.raycast import Hits
from geosem.data.synth.world import N_CLASSES, SKY
from geosem.geometry.canvas import latlon_to_world_px, mercator_mpp, world_px_to_latlon

PRODUCER = "synthetic-exact"
HEIGHT_PERCENTILES = (0, 5, 50, 95, 100)  # raw_percentiles of sat_height, metres


@dataclass(frozen=True)
class MercatorFrame:
    """City metres (x east, y north) <-> global Web-Mercator pixels at ``zoom``.

    The origin is the integer world pixel ``(row0, col0)`` nearest the style's anchor; one
    pixel is ``mpp`` metres (``mercator_mpp`` at the anchor latitude; its change across a
    synthetic city is below 1e-4 px).
    """

    row0: float
    col0: float
    mpp: float
    zoom: int

    @classmethod
    def at(cls, lat: float, lon: float, zoom: int) -> MercatorFrame:
        r, c = latlon_to_world_px(lat, lon, zoom)
        r, c = float(np.round(r)), float(np.round(c))
        lat0, _ = world_px_to_latlon(r, c, zoom)
        return cls(r, c, mercator_mpp(float(lat0), zoom), zoom)

    def px_to_xy(self, row, col) -> tuple[np.ndarray, np.ndarray]:
        return (np.asarray(col) - self.col0) * self.mpp, -(np.asarray(row) - self.row0) * self.mpp

    def xy_to_px(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        return self.row0 - np.asarray(y) / self.mpp, self.col0 + np.asarray(x) / self.mpp

    def xy_to_latlon(self, x, y) -> tuple[float, float]:
        r, c = self.xy_to_px(x, y)
        lat, lon = world_px_to_latlon(r, c, self.zoom)
        return float(lat), float(lon)


def write_image(path: Path, rgb: np.ndarray, jpeg_quality: int = 92) -> None:
    """Write an RGB uint8 image (jpg or png by suffix) through OpenCV."""
    path.parent.mkdir(parents=True, exist_ok=True)
    params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality] if path.suffix == ".jpg" else []
    if not cv2.imwrite(os.fspath(path), np.ascontiguousarray(rgb[..., ::-1]), params):
        raise OSError(f"could not write image {path}")


def provenance(size_hw, preset: str, seed: int) -> T.Provenance:
    return T.Provenance(PRODUCER, SYNTH_VERSION, list(size_hw), extra={"preset": preset, "seed": seed})


def ground_targets(hits: Hits) -> dict[str, dict[str, np.ndarray]]:
    """``grd_depth`` and ``grd_sem`` tensors of one ground image's exact hits."""
    probs = np.stack([hits.cls == c for c in range(N_CLASSES)], 0).astype(np.float16)
    valid = hits.valid & (hits.cls != SKY)
    return {
        "grd_depth": {
            "depth_m": np.where(valid, hits.depth, 0).astype(np.float32),
            "valid": valid.astype(np.uint8),
            "scale": np.ones(1, np.float32),
        },
        "grd_sem": {"probs": probs},
    }


def tile_targets(tile: dict) -> dict[str, dict[str, np.ndarray]]:
    """``sat_height`` (min-max per tile, raw percentiles in metres) and ``sat_sem`` tensors."""
    h = tile["height_m"]
    pct = np.percentile(h, HEIGHT_PERCENTILES).astype(np.float32)
    span = max(float(pct[-1] - pct[0]), 1e-6)
    return {
        "sat_height": {"height": ((h - pct[0]) / span).astype(np.float32), "raw_percentiles": pct},
        "sat_sem": {"probs": tile["probs"].astype(np.float16)},
    }


class TargetSink:
    """Writes exact targets and, at the end, one manifest per kind."""

    def __init__(self, targets_dir: Path, preset: str, seed: int):
        self.dir, self.preset, self.seed = targets_dir, preset, seed
        self.prov: dict[str, T.Provenance] = {}
        self.count: dict[str, int] = {}

    def put(self, rel: str, by_kind: dict[str, dict[str, np.ndarray]]) -> None:
        for kind, tensors in by_kind.items():
            size = next(iter(tensors.values())).shape[-2:]
            prov = self.prov.setdefault(kind, provenance(size, self.preset, self.seed))
            if list(size) != prov.input_size:
                raise ValueError(f"{kind} target of {rel} is {list(size)}, others are {prov.input_size}")
            T.write_target(self.dir, kind, rel, tensors, prov)
            self.count[kind] = self.count.get(kind, 0) + 1

    def close(self) -> None:
        for kind, prov in self.prov.items():
            T.write_manifest(self.dir, kind, prov, self.count[kind])
