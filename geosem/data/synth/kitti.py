"""Synthetic drives written in the KITTI "HighlyAccurate" layout (``<out>/KITTI``).

Heading convention: KITTI's oxts field 5 (yaw) is in radians, 0 = east, counter-clockwise
positive; GeoSem's yaw is a compass heading in degrees, 0 = north, clockwise positive. They are
related by ``kitti_yaw_rad = pi / 2 - radians(compass_yaw_deg)`` (wrapped to ``[-pi, pi)``).
The satellite map of a frame is centred on the GPS (oxts) position; the camera sits
``CAM_FROM_GPS_M`` = 1.08 m ahead of and 0.26 m to the right of it, like the offset the
reference loaders apply (``CameraGPS_shift_left``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from geosem.data.synth.common import MercatorFrame, TargetSink, ground_targets, tile_targets, write_image
from geosem.data.synth.presets import STYLES, Preset
from geosem.data.synth.render import pinhole_rays, render_ground, render_tile
from geosem.data.synth.world import WorldFrame, build_world
from geosem.geometry import (
    KITTI_CAM_FROM_GPS_RF,
    SE2,
    PinholeCamera,
    enu_heading_from_yaw,
    yaw_from_enu_heading,
)
from geosem.geometry.canvas import mercator_mpp

CAM_HEIGHT_M = 1.65
CAM_FROM_GPS_M = KITTI_CAM_FROM_GPS_RF  # camera in the vehicle's ground frame: (right, forward) metres
KITTI_HW = (375, 1242)
KITTI_SAT_PX = 512
KITTI_MPP_512 = mercator_mpp(49.015, 18, scale=2.0)  # 0.19583 m/px, the real satmaps' scale
# P_rect_02 of KITTI raw (2011_09_26) at 375 x 1242; other presets scale it
P_RECT_02 = np.array(
    [[721.5377, 0.0, 609.5593, 44.85728], [0.0, 721.5377, 172.854, 0.2163791], [0.0, 0.0, 1.0, 0.002745884]]
)
DATES = ("2000_01_01", "2000_01_02")  # training / same-area test area, cross-area test area
AREAS = ("SynthK1", "SynthK2")
FRAME_STEP_M = 3.0


def compass_to_kitti_yaw_rad(yaw_deg: float) -> float:
    """Compass yaw (deg) -> KITTI oxts yaw (rad, 0 east, CCW): ``geometry.enu_heading_from_yaw``."""
    return float(enu_heading_from_yaw(yaw_deg))


def kitti_yaw_rad_to_compass(yaw_rad: float) -> float:
    """Inverse of :func:`compass_to_kitti_yaw_rad`, degrees in ``[-180, 180)``."""
    return float(yaw_from_enu_heading(yaw_rad))


def intrinsics(height: int, width: int) -> np.ndarray:
    """``P_rect_02`` ``[3, 4]`` for an image of ``height x width`` (scaled from KITTI's size)."""
    cam = PinholeCamera(torch.as_tensor(P_RECT_02[:, :3]), *KITTI_HW).scaled(height, width)
    P = np.zeros((3, 4))
    P[:, :3] = cam.K.double().numpy()
    P[0, 3] = P_RECT_02[0, 3] * width / KITTI_HW[1]
    P[1, 3] = P_RECT_02[1, 3] * height / KITTI_HW[0]
    P[2, 3] = P_RECT_02[2, 3]
    return P


def calib_text(height: int, width: int) -> str:
    P = intrinsics(height, width)
    eye = " ".join(f"{v:.6e}" for v in np.eye(3).ravel())
    lines = ["calib_time: 01-Jan-2000 00:00:00", "corner_dist: 9.950000e-02"]
    for cam, tx in (("00", 0.0), ("01", -387.5744), ("02", P_RECT_02[0, 3]), ("03", -339.5242)):
        Pc = P.copy()
        Pc[0, 3] = tx * width / KITTI_HW[1]
        lines += [
            f"S_{cam}: {width:.6e} {height:.6e}",
            f"K_{cam}: " + " ".join(f"{v:.6e}" for v in P[:, :3].ravel()),
            f"D_{cam}: " + " ".join(["0.000000e+00"] * 5),
            f"R_{cam}: {eye}",
            f"T_{cam}: 0.000000e+00 0.000000e+00 0.000000e+00",
            f"S_rect_{cam}: {width:.6e} {height:.6e}",
            f"R_rect_{cam}: {eye}",
            f"P_rect_{cam}: " + " ".join(f"{v:.6e}" for v in Pc.ravel()),
        ]
    return "\n".join(lines) + "\n"


def oxts_line(lat: float, lon: float, yaw_deg: float) -> str:
    """30 space-separated oxts values; only lat, lon and yaw (field 5) carry information."""
    vals = [f"{lat:.14f}", f"{lon:.14f}", "116.0", "0.0", "0.0", f"{compass_to_kitti_yaw_rad(yaw_deg):.10f}"]
    vals += ["0.0"] * 19 + ["4", "10", "4", "4", "4"]
    return " ".join(vals) + "\n"


def drive_poses(world, n_frames: int, rng: np.random.Generator) -> list[tuple[np.ndarray, float]]:
    """Camera positions (city metres) and compass yaws along the right lane of one street."""
    vertical = bool(rng.integers(2))
    streets = world.streets[0 if vertical else 1]
    length = n_frames * FRAME_STEP_M
    c, w = min(streets, key=lambda s: abs(s[0] - rng.uniform(-20, 20)))
    sign = 1 if rng.integers(2) else -1
    start = -sign * length / 2 + rng.uniform(-5, 5)
    yaw = (0.0 if sign > 0 else 180.0) if vertical else (90.0 if sign > 0 else -90.0)
    lane = c + (w / 4 if vertical else -w / 4) * sign  # right-hand traffic
    poses = []
    for k in range(n_frames):
        a = start + sign * k * FRAME_STEP_M
        xy = np.array([lane, a]) if vertical else np.array([a, lane])
        poses.append((xy, yaw + float(rng.uniform(-3, 3))))
    return poses


def area_frame(preset: Preset, tile_m: float) -> WorldFrame:
    half = preset.kitti_frames * FRAME_STEP_M / 2 + 30.0 + tile_m / 2 + preset.margin_m
    return WorldFrame.covering(-half, half, -half, half, preset.world_res_m)


def write_frame(root: Path, world, mf, rel_id: str, cam_xy, yaw: float, preset: Preset, sink, rng) -> None:
    """One frame: image, oxts, satmap centred on the GPS position, exact targets."""
    date, drive, frame = rel_id.split("/")
    K = intrinsics(*preset.pinhole_hw)[:, :3]

    def rays(h, w):
        Ks = PinholeCamera(torch.as_tensor(K), *preset.pinhole_hw).scaled(h, w).K.double().numpy()
        return pinhole_rays(Ks, h, w, yaw)

    rgb, hits = render_ground(
        world, cam_xy, CAM_HEIGHT_M, rays, preset.pinhole_hw, preset.supersample, preset.max_range_m, rng
    )
    img_rel = f"raw_data/{date}/{drive}/image_02/data/{frame}.png"
    write_image(root / img_rel, rgb)
    sink.put(img_rel, ground_targets(hits))
    T_sat_from_grd = SE2.from_yaw_t(torch.tensor([yaw]), torch.zeros(1, 2, dtype=torch.float64))
    offset = T_sat_from_grd.apply(torch.tensor([CAM_FROM_GPS_M], dtype=torch.float32))[0].double().numpy()
    gps_xy = np.asarray(cam_xy) - offset
    lat, lon = mf.xy_to_latlon(*gps_xy)
    oxts = root / f"raw_data/{date}/{drive}/oxts/data/{frame}.txt"
    oxts.parent.mkdir(parents=True, exist_ok=True)
    oxts.write_text(oxts_line(lat, lon, yaw), encoding="utf-8")
    mpp = KITTI_MPP_512 * KITTI_SAT_PX / preset.kitti_tile_px
    tile = render_tile(world, gps_xy, preset.kitti_tile_px, mpp, rng)
    sat_rel = f"satmap/{date}/{drive}/{frame}.png"
    write_image(root / sat_rel, tile["rgb"])
    sink.put(sat_rel, tile_targets(tile))


def n_items(preset: Preset) -> int:
    return sum(preset.kitti_drives) * preset.kitti_frames


def _split_lines(ids_by_area: list[list[list[str]]], rng: np.random.Generator) -> dict[str, list[str]]:
    area1, area2 = ids_by_area
    if len(area1) >= 2:
        train, test1 = [i for d in area1[:-1] for i in d], list(area1[-1])
    else:
        cut = max(1, (2 * len(area1[0])) // 3)
        train, test1 = area1[0][:cut], area1[0][cut:]
    test2 = [i for d in area2 for i in d]

    def noisy(ids):
        return [f"{i}.png " + " ".join(f"{v:.8g}" for v in rng.uniform(-1, 1, 3)) for i in ids]

    return {
        "train_files.txt": [f"{i}.png" for i in train],
        "test1_files.txt": noisy(test1),
        "test2_files.txt": noisy(test2),
    }


def write_kitti(out: Path, preset: Preset, seed: int, bar) -> dict:
    """Write ``<out>/KITTI``; returns counts and sizes for ``synth_info.json``."""
    root = out / "KITTI"
    sink = TargetSink(root / "targets", preset.name, seed)
    tile_m = KITTI_MPP_512 * KITTI_SAT_PX
    ids_by_area: list[list[list[str]]] = []
    drive_no = 1
    for a, (date, area, n_drives) in enumerate(zip(DATES, AREAS, preset.kitti_drives)):
        style = STYLES[area]
        mf = MercatorFrame.at(style.lat, style.lon, 20)
        world = build_world(style, area_frame(preset, tile_m), np.random.default_rng([seed, 100 + a, 0]))
        (root / "raw_data" / date).mkdir(parents=True, exist_ok=True)
        (root / "raw_data" / date / "calib_cam_to_cam.txt").write_text(calib_text(*preset.pinhole_hw))
        rng = np.random.default_rng([seed, 100 + a, 1])
        drives = []
        for _ in range(n_drives):
            drive = f"{date}_drive_{drive_no:04d}_sync"
            drive_no += 1
            ids = []
            for k, (xy, yaw) in enumerate(drive_poses(world, preset.kitti_frames, rng)):
                rel_id = f"{date}/{drive}/{k:010d}"
                write_frame(root, world, mf, rel_id, xy, yaw, preset, sink, rng)
                ids.append(rel_id)
                bar.update(1)
            drives.append(ids)
        ids_by_area.append(drives)
    sink.close()
    splits = _split_lines(ids_by_area, np.random.default_rng([seed, 199]))
    for fname, lines in splits.items():
        (root / fname).write_text("".join(x + "\n" for x in lines), encoding="utf-8")
    return {
        "frames": {k: len(v) for k, v in splits.items()},
        "image_hw": list(preset.pinhole_hw),
        "sat_px": preset.kitti_tile_px,
        "sat_mpp": tile_m / preset.kitti_tile_px,
        "cam_height_m": CAM_HEIGHT_M,
    }
