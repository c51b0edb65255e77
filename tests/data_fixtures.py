"""Small hand-made VIGOR / KITTI trees for the data tests (real label lines, tiny images)."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
from omegaconf import OmegaConf

from geosem.data.config import DataConfig


def shared_data_dir() -> Path:
    """The project's real label samples (``../shared/data`` beside the checkout): the
    ``GEOSEM_SHARED_DATA`` variable, else the folder beside the repository, else /work/shared/data."""
    env = os.environ.get("GEOSEM_SHARED_DATA")
    candidates = [Path(env)] if env else []
    candidates += [Path(__file__).resolve().parents[2] / "shared" / "data", Path("/work/shared/data")]
    return next((c for c in candidates if c.is_dir()), candidates[0])


SHARED = shared_data_dir()
VIGOR_LABELS = SHARED / "vigor_labels"
KITTI_SPLITS = SHARED / "kitti_splits"
P_RECT_02 = ("7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 "
             "1.728540e+02 2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03")


def data_cfg(**kw):
    cfg = OmegaConf.structured(DataConfig)
    return OmegaConf.merge(cfg, kw)


def pano_image(h: int, w: int, seed: int) -> np.ndarray:
    """A panorama whose columns are all different (so a roll can be read back exactly)."""
    rng = np.random.default_rng(seed)
    col = np.arange(w)
    img = np.zeros((h, w, 3), np.uint8)
    img[..., 0] = (col * 255 // w)[None, :]
    img[..., 1] = (np.arange(h) * 255 // h)[:, None]
    img[..., 2] = rng.integers(0, 255, (1, w))
    return img


def write_image(path: Path, img: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    ok, buf = cv2.imencode(path.suffix, cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    assert ok
    buf.tofile(str(path))


def real_lines(city: str, n: int, which: str = "same_area_balanced_train__corrected.txt") -> list[str]:
    return (VIGOR_LABELS / city / which).read_text().splitlines()[:n]


def make_vigor(root: Path, cities=("NewYork", "Seattle"), n: int = 4, tile_px: int = 128,
               pano_hw=(64, 128), label_root: str = "splits__corrected", cross_stem: bool = True) -> Path:
    """``root/VIGOR`` with ``n`` real train and test lines per city and every image they name."""
    vroot = root / "VIGOR"
    suffix = "__corrected" if "corrected" in label_root else ""
    for ci, city in enumerate(cities):
        train = real_lines(city, n)
        test = real_lines(city, n, "same_area_balanced_test__corrected.txt")
        lab = vroot / label_root / city
        lab.mkdir(parents=True, exist_ok=True)
        (lab / f"same_area_balanced_train{suffix}.txt").write_text("\n".join(train) + "\n")
        (lab / f"same_area_balanced_test{suffix}.txt").write_text("\n".join(test) + "\n")
        if cross_stem:
            (lab / f"pano_label_balanced{suffix}.txt").write_text("\n".join(train + test) + "\n")
        for k, line in enumerate(train + test):
            f = line.split()
            write_image(vroot / city / "panorama" / f[0], pano_image(*pano_hw, seed=100 * ci + k))
            for sat in f[1::3]:
                tile = np.full((tile_px, tile_px, 3), 40 + 10 * k, np.uint8)
                tile[: tile_px // 2, :, 0] = 200  # north half reddish: orientation is visible
                write_image(vroot / city / "satellite" / sat, tile)
    return vroot


def oxts_line(heading_rad: float) -> str:
    vals = [49.0, 8.4, 110.0, 0.01, 0.02, heading_rad] + [0.0] * 24
    return " ".join(f"{v:.6f}" for v in vals)


def make_kitti(root: Path, n: int = 3, tile_px: int = 128, grd_hw=(75, 248), headings=None) -> Path:
    """``root/KITTI`` with the first ``n`` real lines of each split file and their files."""
    kroot = root / "KITTI"
    kroot.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    for name in ("train_files.txt", "test1_files.txt", "test2_files.txt"):
        lines = (KITTI_SPLITS / name).read_text().splitlines()[:n]
        (kroot / name).write_text("\n".join(lines) + "\n")
        for k, line in enumerate(lines):
            date, drive, frame = line.split()[0][:-4].split("/")
            raw = kroot / "raw_data" / date
            raw.mkdir(parents=True, exist_ok=True)
            (raw / "calib_cam_to_cam.txt").write_text(f"calib_time: x\nP_rect_02: {P_RECT_02}\n")
            heading = headings[k] if headings is not None else float(rng.uniform(-np.pi, np.pi))
            ox = raw / drive / "oxts" / "data" / f"{frame}.txt"
            ox.parent.mkdir(parents=True, exist_ok=True)
            ox.write_text(oxts_line(heading) + "\n")
            write_image(raw / drive / "image_02" / "data" / f"{frame}.png", pano_image(*grd_hw, seed=k))
            tile = np.zeros((tile_px, tile_px, 3), np.uint8)
            tile[..., 0] = (np.arange(tile_px) * 255 // tile_px)[None, :]
            tile[..., 1] = (np.arange(tile_px) * 255 // tile_px)[:, None]
            write_image(kroot / "satmap" / date / drive / f"{frame}.png", tile)
    return kroot
