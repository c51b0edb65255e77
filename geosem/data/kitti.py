"""KITTI loader (the HighlyAccurate split) expressed in GeoSem's conventions.

Layout (``root`` = the ``KITTI`` folder; split files in ``data.split_dir`` or ``root``)::

    raw_data/<date>/calib_cam_to_cam.txt                    (P_rect_02 -> K)
    raw_data/<date>/<drive>/image_02/data/<frame>.png       (ground image)
    raw_data/<date>/<drive>/oxts/data/<frame>.txt           (field 5: heading, rad, 0 = east, CCW)
    satmap/<date>/<drive>/<frame>.png                       (north-up tile centred on the GPS)
    {train,test1,test2}_files.txt                           (test lines: path dx dy dtheta)

Pose (see docs/data.md): the native tile is north-up and centred on the GPS. The camera sits
at ``R(psi) @ (0.26, 1.08)`` m (right, forward) from the GPS, ``psi`` the compass heading.
The noise ``(dx, dy, dtheta)`` in ``[-1, 1]`` moves the camera ``dx * shift_range_m`` forward and
``dy * shift_range_m`` to the left of where it truly is relative to the tile centre: the tile
window is re-centred on ``-R(psi) @ (-dy S, dx S)``; ``prior_yaw_deg = psi + dtheta * rot_range_deg``.
``kitti_tile=north_up`` keeps the tile north-up (window shift rounded to whole input pixels,
the label uses the applied shift); ``heading_up`` also rotates the window so the prior heading
points up (HighlyAccurate's protocol; the ground-truth yaw is then ``-dtheta * rot_range_deg``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from geosem.data.io import DataError, check_name, image_size, parse_lines, read_text
from geosem.data.sample import CrossViewDataset, SampleMeta
from geosem.data.vigor import val_split
from geosem.geometry import KITTI_CAM_FROM_GPS_RF, SE2, wrap_deg, yaw_from_enu_heading

KITTI_MPP_512 = 0.19583  # m/px of the 512-px satmap (zoom 18, scale 2, latitude 49.015)
CAM_FROM_GPS_RF = KITTI_CAM_FROM_GPS_RF  # left colour camera relative to the GPS/IMU: (right, forward) m
CAM_HEIGHT_M = 1.65
SPLIT_FILES = {"train": "train_files.txt", "val": "train_files.txt", "test1": "test1_files.txt",
               "test2": "test2_files.txt"}


def compass_from_enu_heading(heading_rad: float) -> float:
    """KITTI oxts heading -> compass yaw in degrees (see :func:`geosem.geometry.yaw_from_enu_heading`)."""
    return float(yaw_from_enu_heading(heading_rad))


def parse_split_line(line: str, path, lineno: int, with_noise: bool):
    """``<date>/<drive>/<frame>.png [dx dy dtheta]`` -> ``(date, drive, frame, noise | None)``."""
    fields = line.split()
    want = 4 if with_noise else 1
    if len(fields) != want:
        what = "'<date>/<drive>/<frame>.png dx dy dtheta'" if with_noise else "'<date>/<drive>/<frame>.png'"
        raise DataError(f"{path}:{lineno}: expected {want} field(s) {what}, got {len(fields)}")
    parts = fields[0].split("/")
    if len(parts) == 3:
        check_name(fields[0], path, lineno, "image path", parts=3)
    if len(parts) != 3 or not parts[2].endswith(".png"):
        raise DataError(f"{path}:{lineno}: expected an image path <date>/<drive>/<frame>.png, "
                        f"got '{fields[0]}'")
    noise = None
    if with_noise:
        try:
            noise = tuple(float(v) for v in fields[1:])
        except ValueError:
            raise DataError(f"{path}:{lineno}: dx dy dtheta must be numbers, got {fields[1:]}") from None
        if not all(-1.0 <= v <= 1.0 for v in noise):
            raise DataError(f"{path}:{lineno}: dx dy dtheta must lie in [-1, 1], got {fields[1:]}")
    return parts[0], parts[1], parts[2][:-4], noise


def read_split(path: Path, with_noise: bool, bad_lines: list[str] | None = None):
    return parse_lines(path, lambda line, p, n: parse_split_line(line, p, n, with_noise),
                       "KITTI split file (data.split_dir or the dataset root)", bad_lines)


def read_intrinsics(path: Path) -> np.ndarray:
    """``K [3, 3]`` of the left colour camera from ``P_rect_02`` of calib_cam_to_cam.txt."""
    if not path.is_file():
        raise DataError(f"{path}: KITTI calibration file not found")
    for line in read_text(path, "KITTI calibration file").splitlines():
        if line.startswith("P_rect_02:"):
            vals = line.split(":", 1)[1].split()
            try:
                P = np.array([float(v) for v in vals], dtype=np.float64)
            except ValueError:
                P = np.zeros(0)
            if P.size != 12:
                raise DataError(f"{path}: P_rect_02 must have 12 numbers, got '{' '.join(vals)}'")
            return P.reshape(3, 4)[:, :3].copy()
    raise DataError(f"{path}: no P_rect_02 line (expected 'P_rect_02: fx 0 cx tx 0 fy cy ty 0 0 1 0')")


def read_heading(path: Path) -> float:
    """Heading (radians, 0 = east, CCW) = field 5 of an oxts data line."""
    fields = read_text(path, "oxts file").split()
    try:
        return float(fields[5])
    except (IndexError, ValueError):
        raise DataError(f"{path}: expected an oxts line of 30 numbers with the heading in field 5") from None


def kitti_pose(psi_deg: float, noise, S: float, R_deg: float, mode: str, round_m: float) -> dict:
    """Pose of the camera in the presented tile for heading ``psi_deg`` and noise ``(dx, dy, dθ)``.

    Returns ``xy_m``, ``yaw_deg``, ``prior_yaw_deg`` (presented frame) and ``warp``
    (``T_nat_from_sat`` as ``(yaw_deg, east_m, north_m)``, or None for no warp).
    """
    dx, dy, dth = noise
    T_nat_from_veh = SE2.from_yaw_t(torch.tensor([psi_deg]), torch.zeros(1, 2))
    t_cam = T_nat_from_veh.apply(torch.tensor([list(CAM_FROM_GPS_RF)]))
    centre = -T_nat_from_veh.apply(torch.tensor([[-dy * S, dx * S]]))  # window centre, native metres
    prior = psi_deg + dth * R_deg
    if mode == "north_up":
        a = 0.0
        centre = torch.round(centre / round_m) * round_m
    elif mode == "heading_up":
        a = prior
    else:
        raise ValueError(f"data.kitti_tile must be 'north_up' or 'heading_up', got '{mode}'")
    T_nat_from_sat = SE2.from_yaw_t(torch.tensor([a]), centre)
    T_sat_from_grd = T_nat_from_sat.inverse() @ SE2.from_yaw_t(torch.tensor([psi_deg]), t_cam)
    xy = T_sat_from_grd.t[0]
    warp = None
    if a != 0.0 or bool(centre.abs().sum() > 0):
        warp = (a, float(centre[0, 0]), float(centre[0, 1]))
    return {"xy_m": (float(xy[0]), float(xy[1])), "yaw_deg": float(T_sat_from_grd.yaw_deg[0]),
            "prior_yaw_deg": float(wrap_deg(prior - a)), "warp": warp}


class KittiDataset(CrossViewDataset):
    """KITTI frames; splits ``train`` / ``val`` (seeded 80/20 of train_files) / ``test1`` /
    ``test2`` / ``test`` (= test1 for ``area=same``, test2 for ``area=cross``)."""

    def __init__(self, cfg, split: str, need_targets=None):
        super().__init__(cfg, split, need_targets)
        if split == "test":
            split = "test2" if cfg.area == "cross" else "test1"
            self.split = split
        if split not in SPLIT_FILES:
            raise ValueError(f"unknown KITTI split '{split}'; known: train, val, test, test1, test2")
        for sub in ("raw_data", "satmap"):
            if not (self.root / sub).is_dir():
                raise DataError(f"dataset root {self.root}: expected folder {self.root / sub} (KITTI layout)")
        split_dir = Path(cfg.split_dir) if cfg.split_dir else self.root
        bad = self.bad_lines if cfg.skip_bad_samples else None
        items = read_split(split_dir / SPLIT_FILES[split], split.startswith("test"), bad)
        if split in ("train", "val"):
            keep = val_split(len(items), float(cfg.val_fraction), int(cfg.val_seed), split)
            items = [items[k] for k in keep]
        self.items = items
        self._K: dict[str, np.ndarray] = {}
        self._native: dict[str, int] = {}

    def __len__(self) -> int:
        return len(self.items)

    def intrinsics(self, date: str) -> np.ndarray:
        if date not in self._K:
            self._K[date] = read_intrinsics(self.root / "raw_data" / date / "calib_cam_to_cam.txt")
        return self._K[date]

    def native_size(self, sat_rel: str) -> int:
        if sat_rel not in self._native:
            h, w = image_size(self.root / sat_rel)
            if h != w:
                raise DataError(f"{self.root / sat_rel}: tile is {h}x{w}, expected a square tile")
            self._native[sat_rel] = h
        return self._native[sat_rel]

    def describe(self, i: int, rng: np.random.Generator | None = None) -> SampleMeta:
        date, drive, frame, noise = self.items[i]
        if noise is None:
            noise = tuple(float(v) for v in (rng or self.rng(i)).uniform(-1.0, 1.0, 3))
        sat_rel = f"satmap/{date}/{drive}/{frame}.png"
        n = self.native_size(sat_rel)
        mpp = float(self.cfg.mpp_override) if self.cfg.mpp_override > 0 else KITTI_MPP_512 * 512 / n
        oxts = self.root / "raw_data" / date / drive / "oxts" / "data" / f"{frame}.txt"
        psi = compass_from_enu_heading(read_heading(oxts))
        mpp_in = mpp * n / self.sat_hw[0]
        pose = kitti_pose(psi, noise, float(self.cfg.shift_range_m), float(self.cfg.rot_range_deg),
                          self.cfg.kitti_tile, mpp_in)
        return SampleMeta(
            sample_id=f"{date}/{drive}/{frame}", city=date,
            grd_rel=f"raw_data/{date}/{drive}/image_02/data/{frame}.png", sat_rel=sat_rel,
            camera="pinhole", cam_height_m=CAM_HEIGHT_M, sat_native_px=n, mpp_native=mpp,
            xy_m=pose["xy_m"], yaw_deg=pose["yaw_deg"], K_native=self.intrinsics(date),
            sat_warp=pose["warp"], extra={"prior_yaw_deg": pose["prior_yaw_deg"]},
        )
