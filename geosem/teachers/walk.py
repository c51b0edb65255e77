"""List the images of a dataset view, with what each teacher needs to know about them.

Targets are per image (not per sample: a VIGOR tile serves several panoramas), so this walks
the on-disk layouts directly, sorted so every process of a multi-device run sees the same list:

- ``vigor`` / ``dressd``: ``<root>/<City>/panorama/*.jpg|png`` (equirect, 2.5 m) and
  ``<root>/<City>/satellite/*.png|jpg``;
- ``kitti``: ``<root>/raw_data/<date>/<drive>/image_02/data/*.png`` (pinhole, 1.65 m, ``K`` from
  ``P_rect_02`` of ``<root>/raw_data/<date>/calib_cam_to_cam.txt``) and every ``*.png`` under
  ``<root>/satmap``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geosem.teachers.base import ImageMeta

DATASETS = ("vigor", "kitti", "dressd")
CAM_HEIGHT_M = {"vigor": 2.5, "dressd": 2.5, "kitti": 1.65}
_IMAGE_EXT = (".jpg", ".jpeg", ".png")


@dataclass(frozen=True)
class ImageItem:
    path: Path  # absolute image path
    meta: ImageMeta  # meta.relpath names the target file


def camera_of(dataset: str, view: str) -> str:
    if view == "sat":
        return "satellite"
    return "pinhole" if dataset == "kitti" else "equirect"


def _images(folder: Path, pattern: str) -> list[Path]:
    return sorted(p for p in folder.glob(pattern) if p.suffix.lower() in _IMAGE_EXT and p.is_file())


def read_kitti_K(calib: Path, key: str = "P_rect_02") -> np.ndarray:
    """``[3, 3]`` intrinsics from a KITTI ``calib_cam_to_cam.txt`` (the left 3x3 of ``P_rect_02``)."""
    if not calib.is_file():
        raise FileNotFoundError(f"{calib}: KITTI calibration file not found (needed for {key})")
    for n, line in enumerate(calib.read_text(encoding="utf-8").splitlines(), 1):
        name, _, values = line.partition(":")
        if name.strip() == key:
            try:
                P = np.array([float(v) for v in values.split()], np.float32)
            except ValueError:
                raise ValueError(f"{calib}:{n}: {key} must be 12 numbers, got {values.strip()!r}") from None
            if P.size != 12:
                raise ValueError(f"{calib}:{n}: {key} must be 12 numbers, got {P.size}")
            return P.reshape(3, 4)[:, :3].copy()
    raise ValueError(f"{calib}: no {key} line")


def _vigor(root: Path, view: str, dataset: str) -> list[ImageItem]:
    sub, pattern = ("panorama", "*/panorama/*") if view == "grd" else ("satellite", "*/satellite/*")
    camera = camera_of(dataset, view)
    h = CAM_HEIGHT_M[dataset] if view == "grd" else 0.0
    paths = _images(root, pattern)
    if not paths:
        raise FileNotFoundError(f"no images under {root}/<City>/{sub}/ (expected the {dataset} layout "
                                "<root>/<City>/panorama/*.jpg and <root>/<City>/satellite/*.png)")
    return [ImageItem(p, ImageMeta(p.relative_to(root).as_posix(), view, camera, h)) for p in paths]


def _kitti(root: Path, view: str) -> list[ImageItem]:
    if view == "sat":
        paths = sorted(p for p in (root / "satmap").rglob("*.png") if p.is_file())
        if not paths:
            raise FileNotFoundError(f"no satellite tiles under {root}/satmap/ "
                                    "(expected satmap/<date>/<drive>/*.png)")
        return [ImageItem(p, ImageMeta(p.relative_to(root).as_posix(), "sat", "satellite")) for p in paths]
    paths = _images(root, "raw_data/*/*/image_02/data/*")
    if not paths:
        raise FileNotFoundError(f"no images under {root}/raw_data/<date>/<drive>/image_02/data/ "
                                "(KITTI layout)")
    Ks: dict[str, np.ndarray] = {}
    items = []
    for p in paths:
        date = p.relative_to(root).parts[1]
        if date not in Ks:
            Ks[date] = read_kitti_K(root / "raw_data" / date / "calib_cam_to_cam.txt")
        meta = ImageMeta(p.relative_to(root).as_posix(), "grd", "pinhole", CAM_HEIGHT_M["kitti"], Ks[date])
        items.append(ImageItem(p, meta))
    return items


def list_images(dataset: str, root: str | Path, view: str) -> list[ImageItem]:
    """Every image of ``view`` (grd | sat) in ``dataset`` under ``root``, sorted by path."""
    if dataset not in DATASETS:
        raise ValueError(f"unknown dataset {dataset!r}; known: {', '.join(DATASETS)}")
    if view not in ("grd", "sat"):
        raise ValueError(f"unknown view {view!r}; expected grd or sat")
    r = Path(root)
    if not r.is_dir():
        raise FileNotFoundError(f"dataset root {r} is not a folder")
    return _kitti(r, view) if dataset == "kitti" else _vigor(r, view, dataset)


def shard(items: list, rank: int, world_size: int) -> list:
    """This process's disjoint share: every ``world_size``-th item from ``rank``."""
    return items[rank::world_size]
