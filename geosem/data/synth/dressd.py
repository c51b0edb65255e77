"""Synthetic cities written in the DReSS-D (VIGOR ``splits_new``) layout (``<out>/DReSS-D``).

The eight DReSS cities by name, at their real latitudes (so the tile width, 224 zoom-18
Web-Mercator pixels, runs from 83 m in London to 123 m in Rio as on the real set), each drawn
in one of the synthetic VIGOR city styles. Tiles are ``tile_px`` pixels covering a 224-px
zoom-18 tile; centres 112 zoom-18 px apart; label offsets in 224-px units from the tile centre;
label files ``splits_new/<City>/{satellite_list, same_area_balanced_train, same_area_balanced_test,
pano_label_balanced}.txt`` (no ``__corrected`` suffix). Read with ``data.dataset: dressd``,
``data.tile_zoom: 18``, ``data.tile_ref_px: 224`` (``dressd_unknown_base.yaml``).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from geosem.data.synth.common import TargetSink
from geosem.data.synth.presets import STYLES, Preset
from geosem.data.synth.vigor import CAM_HEIGHT_M, Layout, write_city, write_labels

ROOT = "DReSS-D"
LAYOUT = Layout(zoom=18, native=224, label_root="splits_new", suffix="")
CITIES = {  # name: (lat, lon, synthetic style drawn)
    "Chicago": (41.8781, -87.6298, "SynthD"),
    "Johannesburg": (-26.2041, 28.0473, "SynthC"),
    "London": (51.5074, -0.1278, "SynthA"),
    "Rio": (-22.9068, -43.1729, "SynthC"),
    "Sydney": (-33.8688, 151.2093, "SynthB"),
    "Taipei": (25.0330, 121.5654, "SynthA"),
    "Tokyo": (35.6762, 139.6503, "SynthD"),
    "Vancouver": (49.2827, -123.1207, "SynthB"),
}


def style(name: str):
    lat, lon, base = CITIES[name]
    return dataclasses.replace(STYLES[base], name=name, lat=lat, lon=lon)


def n_items(preset: Preset) -> int:
    rows, cols = preset.dressd_lattice
    return len(CITIES) * (rows * cols + preset.dressd_panos_per_city)


def write_dressd(out: Path, preset: Preset, seed: int, bar) -> dict:
    """Write ``<out>/DReSS-D``; returns counts and sizes for ``synth_info.json``."""
    root = out / ROOT
    sink = TargetSink(root / "targets", preset.name, seed)
    info = {"cities": {}}
    for k, name in enumerate(CITIES):
        city = write_city(root, 100 + k, name, preset, seed, sink, bar, style(name), preset.dressd_lattice,
                          preset.dressd_panos_per_city, LAYOUT)
        write_labels(root, name, city, np.random.default_rng([seed, 100 + k, 3]), LAYOUT)
        info["cities"][name] = {
            "tiles": len(city["tiles"]),
            "panoramas": len(city["lines"]),
            "sat_mpp": city["mpp_tile"],
            "sat_mpp_224": city["mpp_tile"] * preset.tile_px / LAYOUT.native,
            "tile_m": city["mpp_tile"] * preset.tile_px,
        }
    sink.close()
    info.update(pano_hw=list(preset.pano_hw), tile_px=preset.tile_px, cam_height_m=CAM_HEIGHT_M)
    return info
