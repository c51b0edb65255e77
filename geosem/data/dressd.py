"""DReSS-D: a VIGOR-layout data set configured by its city lists, label root and resolution.

DReSS copies VIGOR's ``splits_new`` layout (eight cities, north-aligned 2048x1024 panoramas,
zoom-18 tiles). The decentrality variant DReSS-D has no public description beyond the paper,
so it is read exactly like VIGOR (same label line format and splits) with three assumptions,
documented in docs/data.md:

- cities come from ``data.cities`` (same area) or ``data.train_cities`` / ``data.test_cities``
  (cross area); there are no default city lists;
- resolution: ``data.mpp_override`` (metres per native pixel) or ``data.city_mpp`` (per city at
  640 px), else Web-Mercator at the tile latitude and ``data.tile_zoom`` (set it to 18);
- the label root is ``data.label_root`` (``splits_new`` for the released layout).
"""

from __future__ import annotations

from geosem.data.io import DataError
from geosem.data.vigor import VigorDataset


class DressDDataset(VigorDataset):
    """DReSS-D in the VIGOR layout (no built-in per-city table: see the module docstring)."""

    mpp_table: dict[str, float] = {}

    def __init__(self, cfg, split: str, need_targets=None):
        if cfg.area == "cross" and not (cfg.train_cities and cfg.test_cities):
            raise DataError(
                "DReSS-D cross-area needs data.train_cities and data.test_cities (no default city lists)"
            )
        super().__init__(cfg, split, need_targets)
