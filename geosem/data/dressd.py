"""DReSS-D: a VIGOR-layout data set configured by its city lists, label root and resolution.

DReSS copies VIGOR's ``splits_new`` layout (eight cities, north-aligned 2048x1024 panoramas,
zoom-18 tiles). The decentrality variant DReSS-D has no public description beyond the paper,
so it is read exactly like VIGOR (same label line format and splits) with these settings,
documented in docs/data.md:

- cities: DReSS's public code (SummerpanKing/DReSS, ``auxgeo/dataset/skymap.py``) trains and
  tests same-area on all eight cities (:data:`DRESS_CITIES`, from each city's
  ``same_area_balanced_{train,test}.txt``) and cross-area on :data:`DRESS_CROSS_TRAIN` ->
  :data:`DRESS_CROSS_TEST` (from ``pano_label_balanced.txt``); the label files themselves do not
  say which cities are train or test, so the configs carry those lists (``data.cities`` /
  ``train_cities`` / ``test_cities``) and a city missing from the root is an error that names it,
  the folder it was looked for in and the files expected there;
- resolution: one reference tile is ``data.tile_ref_px`` (224: DReSS's code calls 224 px "the
  origin size of reference") zoom-``data.tile_zoom`` (18) Web-Mercator pixels at the tile's
  latitude, ``156543.03392 cos(lat) / 2^18`` m each, whatever size it is stored at: 224 px cover
  83 m (London) to 123 m (Rio), not the 71 m of the ground grid (docs/data.md "DReSS-D");
  ``data.mpp_override`` / ``data.city_mpp`` replace that rule;
- label offsets: VIGOR's centre convention in ``tile_ref_px`` units (``row = 112 + dr`` of a
  224-px tile); DReSS's public retrieval code reads the first two numbers as the camera's pixel
  position instead, unverified for DReSS-D (docs/data.md);
- the label root is ``data.label_root`` (``splits_new`` for the released layout).
"""

from __future__ import annotations

from geosem.data.io import DataError
from geosem.data.vigor import VigorDataset, label_file

DRESS_CITIES = ["Chicago", "Johannesburg", "London", "Rio", "Sydney", "Taipei", "Tokyo", "Vancouver"]
DRESS_CROSS_TRAIN = ["Chicago", "London", "Sydney", "Tokyo"]
DRESS_CROSS_TEST = ["Johannesburg", "Rio", "Taipei", "Vancouver"]
DRESS_TILE_PX = 224  # DReSS's reference tile size (its code: "224 is the origin size of reference")
DRESS_ZOOM = 18


def required_cities(cfg, split: str) -> list[str]:
    """The cities a DReSS-D split reads; an empty required list is a DataError saying which key."""
    if cfg.area == "cross":
        key = "test_cities" if split == "test" else "train_cities"
        cities = list(cfg[key])
        if not cities:
            raise DataError(
                f"DReSS-D cross-area needs data.{key} (the label files do not say which cities are "
                f"train or test); DReSS's code uses train_cities={DRESS_CROSS_TRAIN}, "
                f"test_cities={DRESS_CROSS_TEST}"
            )
        return cities
    return list(cfg.cities)


class DressDDataset(VigorDataset):
    """DReSS-D in the VIGOR layout (no built-in per-city m/px table: see the module docstring)."""

    mpp_table: dict[str, float] = {}

    def __init__(self, cfg, split: str, need_targets=None):
        self._check_cities(cfg, split)
        super().__init__(cfg, split, need_targets)

    @staticmethod
    def _check_cities(cfg, split: str) -> None:
        """Every city the split needs has its label folder and label file: else one DataError
        listing each missing city, where it was looked for and the file(s) expected there."""
        from pathlib import Path

        root = Path(str(cfg.root))
        labels = root / str(cfg.label_root)
        if not labels.is_dir():
            return  # VigorDataset reports the missing label root with the folders found
        stem = ("same_area_balanced_test" if split == "test" else "same_area_balanced_train") \
            if cfg.area == "same" else "pano_label_balanced"
        missing = []
        for city in required_cities(cfg, split):
            if not (labels / city).is_dir():
                missing.append(f"{city}: no folder {labels / city} "
                               f"(expected {stem}.txt and satellite_list.txt)")
                continue
            try:
                label_file(root, str(cfg.label_root), city, stem)
            except DataError as e:
                missing.append(f"{city}: {e}")
        if missing:
            found = sorted(p.name for p in labels.iterdir() if p.is_dir())
            raise DataError(
                f"DReSS-D {cfg.area}-area split '{split}' under {labels}: " + "; ".join(missing)
                + f" (cities found there: {', '.join(found) or 'none'})"
            )
