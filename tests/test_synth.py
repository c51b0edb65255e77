"""Synthetic world: layouts, determinism, label geometry and exact-target geometry (tiny preset)."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from geosem.data import targets as T
from geosem.data.synth import generate, get_preset
from geosem.data.synth.kitti import CAM_FROM_GPS_M, compass_to_kitti_yaw_rad, kitti_yaw_rad_to_compass
from geosem.data.synth.raycast import column_directions
from geosem.geometry import SE2, EquirectCamera, PinholeCamera, SatelliteCanvas, latlon_to_world_px
from geosem.geometry.canvas import mercator_mpp, vigor_offset_to_rowcol
from geosem.geometry.se2 import angle_error_deg

PRESET = get_preset("tiny")
LABELS = "splits__corrected"
PAVED, BUILDING = 0, 1


@pytest.fixture(scope="module")
def out(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("synth")
    generate("tiny", d, seed=3, progress=False)
    return d


def _lines(out: Path, city: str, name: str) -> list[list[str]]:
    return [ln.split() for ln in (out / "VIGOR" / LABELS / city / name).read_text().splitlines()]


def _tile_latlon(name: str) -> tuple[float, float]:
    lat, lon = name[len("satellite_") : -len(".png")].split("_")
    return float(lat), float(lon)


def test_vigor_layout(out):
    root = out / "VIGOR"
    for city in PRESET.vigor_cities:
        panos = sorted((root / city / "panorama").glob("*,.jpg"))
        tiles = sorted((root / city / "satellite").glob("satellite_*_*.png"))
        assert len(panos) == PRESET.panos_per_city and len(tiles) == PRESET.lattice[0] * PRESET.lattice[1]
        assert cv2.imread(str(panos[0])).shape == (*PRESET.pano_hw, 3)
        assert cv2.imread(str(tiles[0])).shape == (PRESET.tile_px, PRESET.tile_px, 3)
        sats = (root / LABELS / city / "satellite_list.txt").read_text().split()
        assert sorted(sats) == sorted(t.name for t in tiles)
        train = _lines(out, city, "same_area_balanced_train__corrected.txt")
        test = _lines(out, city, "same_area_balanced_test__corrected.txt")
        assert len(train) + len(test) == len(_lines(out, city, "pano_label_balanced__corrected.txt"))
        for f in train + test:
            assert len(f) == 13 and (root / city / "panorama" / f[0]).is_file()
            assert all((root / city / "satellite" / s).is_file() for s in f[1::3])
            assert all(v.endswith(".0") for v in f[2::3] + f[3::3])
        rel = f"{city}/panorama/{panos[0].name}"
        assert T.read_target(root / "targets", "grd_depth", rel)["depth_m"].shape == PRESET.pano_hw
        sem = T.read_target(root / "targets", "sat_sem", f"{city}/satellite/{tiles[0].name}")["probs"]
        assert sem.shape == (3, PRESET.tile_px, PRESET.tile_px) and sem.dtype == np.float16
    for kind in ("grd_depth", "grd_sem", "sat_height", "sat_sem"):
        man = T.read_manifest(root / "targets", kind)
        assert man["provenance"]["producer"] == "synthetic-exact" and man["n_files"] > 0


def test_label_offsets_match_mercator(out):
    for city in PRESET.vigor_cities:
        for f in _lines(out, city, "pano_label_balanced__corrected.txt"):
            _, lat, lon, _ = f[0].split(",")
            r, c = latlon_to_world_px(float(lat), float(lon), 20)
            for k in range(4):
                tr, tc = latlon_to_world_px(*_tile_latlon(f[1 + 3 * k]), 20)
                dr, dc = float(f[2 + 3 * k]), float(f[3 + 3 * k])
                assert abs((r - tr) - dr) < 1.0 and abs((tc - c) - dc) < 1.0
                assert max(abs(dr), abs(dc)) <= (160 if k == 0 else 320)


def test_deterministic(out, tmp_path):
    generate("tiny", tmp_path, seed=3, datasets="vigor", progress=False)
    city = PRESET.vigor_cities[0]
    name = "same_area_balanced_train__corrected.txt"
    a, b = (d / "VIGOR" / LABELS / city / name for d in (out, tmp_path))
    assert a.read_bytes() == b.read_bytes()
    pano = _lines(out, city, name)[0][0]
    ia, ib = (cv2.imread(str(d / "VIGOR" / city / "panorama" / pano)) for d in (out, tmp_path))
    np.testing.assert_array_equal(ia, ib)
    assert generate("tiny", tmp_path, seed=3, datasets="vigor", progress=False)["skipped"]


def _sat_targets(tdir: Path, rel: str):
    h = T.read_target(tdir, "sat_height", rel)
    p = h["raw_percentiles"]
    raw = p[0] + h["height"] * (p[-1] - p[0])
    return T.read_target(tdir, "sat_sem", rel)["probs"].astype(np.float32), raw


def _rate(ok: np.ndarray) -> float:
    return float(ok.mean()) if ok.size else float("nan")


def _check_lift(p_grd, grd_cls, depth, top_building, T_sat_from_grd, canvas, sem, raw, cam_h, pix_rad):
    """Ground points [N, 3] -> tile; class agreement rates and roof-edge height errors."""
    xy = T_sat_from_grd.apply(torch.as_tensor(p_grd[None, :, :2], dtype=torch.float32))[0]
    rc = canvas.to_pixels(xy).numpy()
    r, c = np.floor(rc[:, 0]).astype(int), np.floor(rc[:, 1]).astype(int)
    n = sem.shape[1]
    inside = (r >= 1) & (r < n - 1) & (c >= 1) & (c < n - 1)
    pad_sem = np.stack([cv2.dilate(s, np.ones((3, 3), np.float32)) for s in sem])
    pad_raw = cv2.dilate(raw, np.ones((3, 3), np.float32))
    paved = inside & (grd_cls == PAVED)
    bld = inside & (grd_cls == BUILDING)
    z_road = p_grd[:, 2] + cam_h
    res = {
        "paved": _rate(sem[:, r[paved], c[paved]].argmax(0) == PAVED),
        "building": _rate(pad_sem[BUILDING, r[bld], c[bld]] >= 0.5),
        "below_roof": _rate(z_road[bld] <= pad_raw[r[bld], c[bld]] + 0.3),
    }
    edge = inside & top_building
    tol = 0.3 + 1.5 * depth[edge] * pix_rad  # a ground pixel's height span at that range
    roof = pad_raw[r[edge], c[edge]]
    res["roof_edge"] = _rate(np.abs(z_road[edge] - roof) < tol)
    return res, int(paved.sum()), int(bld.sum())


def _top_building(cls: np.ndarray) -> np.ndarray:
    """Building pixels whose upper neighbour is sky: the roof line seen from the ground."""
    above = np.concatenate([np.full((1, cls.shape[1]), 254, cls.dtype), cls[:-1]], 0)  # row 0: no edge
    return (cls == BUILDING) & (above == 255)


def _grd_targets(tdir: Path, rel: str):
    d = T.read_target(tdir, "grd_depth", rel)
    sem = T.read_target(tdir, "grd_sem", rel)["probs"].astype(np.float32)
    valid = d["valid"].astype(bool)
    cls = np.where(valid & (sem.sum(0) > 0.5), sem.argmax(0), 255).astype(np.uint8)
    return d["depth_m"], valid, cls


def _summarise(results):
    tot = {k: np.nanmean([r[k] for r in results]) for k in results[0]}
    for k in ("paved", "building", "below_roof"):
        assert tot[k] >= 0.9, tot
    assert tot["roof_edge"] >= 0.8, tot


def test_pano_targets_match_satellite(out):
    root = out / "VIGOR"
    tdir = root / "targets"
    results = []
    for city in PRESET.vigor_cities:
        for f in _lines(out, city, "pano_label_balanced__corrected.txt"):
            depth, valid, cls = _grd_targets(tdir, f"{city}/panorama/{f[0]}")
            h, w = depth.shape
            cam = EquirectCamera(h, w)
            p = (cam.rays(cam.pixel_centres_uv().double()).numpy() * depth[..., None])[valid]
            # the bottom row looks (almost) straight down onto the road 2.5 m below
            e = math.pi / 2 * (1 - 1 / h)
            np.testing.assert_allclose(depth[-1], 2.5 / math.sin(e), rtol=1e-3)
            sem, raw = _sat_targets(tdir, f"{city}/satellite/{f[1]}")
            n = sem.shape[1]
            lat, _ = _tile_latlon(f[1])
            canvas = SatelliteCanvas(n, n, mercator_mpp(lat, 20) * 640 / n)
            row, col = vigor_offset_to_rowcol(float(f[2]), float(f[3]), n)
            t = canvas.to_metres(torch.tensor([[row, col]], dtype=torch.float32))
            pose = SE2.from_yaw_t(torch.zeros(1), t)  # north-aligned panorama: yaw 0
            r, _, _ = _check_lift(
                p,
                cls[valid],
                depth[valid],
                _top_building(cls)[valid],
                pose,
                canvas,
                sem,
                raw,
                2.5,
                math.pi / h,
            )
            results.append(r)
    _summarise(results)


def _read_kitti(root: Path, rel_id: str):
    date, drive, frame = rel_id.split("/")
    vals = (root / "raw_data" / date / drive / "oxts" / "data" / f"{frame}.txt").read_text().split()
    assert len(vals) == 30
    calib = (root / "raw_data" / date / "calib_cam_to_cam.txt").read_text().splitlines()
    P = [ln for ln in calib if ln.startswith("P_rect_02:")][0].split()[1:]
    return float(vals[5]), np.array(P, np.float64).reshape(3, 4)


def test_kitti_layout_and_targets(out):
    root = out / "KITTI"
    train = (root / "train_files.txt").read_text().splitlines()
    assert train and all(len(ln.split()) == 1 for ln in train)
    ids = []
    for name in ("test1_files.txt", "test2_files.txt"):
        for ln in (root / name).read_text().splitlines():
            f = ln.split()
            assert len(f) == 4 and all(-1 <= float(v) <= 1 for v in f[1:])
            ids.append(f[0][:-4])
    results = []
    for rel_id in ids + [t[:-4] for t in train]:
        date, drive, frame = rel_id.split("/")
        img = cv2.imread(str(root / "raw_data" / date / drive / "image_02" / "data" / f"{frame}.png"))
        assert img.shape == (*PRESET.pinhole_hw, 3)
        kitti_yaw, P = _read_kitti(root, rel_id)
        yaw = kitti_yaw_rad_to_compass(kitti_yaw)
        depth, valid, cls = _grd_targets(
            root / "targets", f"raw_data/{date}/{drive}/image_02/data/{frame}.png"
        )
        h, w = depth.shape
        cam = PinholeCamera(torch.as_tensor(P[:, :3]), h, w)
        v, u = torch.meshgrid(
            torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij"
        )
        p = (cam.rays(torch.stack([u, v], -1)).numpy() * depth[..., None])[valid]
        sem, raw = _sat_targets(root / "targets", f"satmap/{date}/{drive}/{frame}.png")
        n = sem.shape[1]
        canvas = SatelliteCanvas(n, n, mercator_mpp(49.015, 18, 2.0) * 512 / n)
        # the satmap is centred on the GPS; the camera is 1.08 m ahead, 0.26 m to the right
        R_only = SE2.from_yaw_t(torch.tensor([yaw]), torch.zeros(1, 2))
        t_cam = R_only.apply(torch.tensor([CAM_FROM_GPS_M], dtype=torch.float32))
        pose = SE2.from_yaw_t(torch.tensor([yaw]), t_cam)
        r, _, _ = _check_lift(
            p,
            cls[valid],
            depth[valid],
            _top_building(cls)[valid],
            pose,
            canvas,
            sem,
            raw,
            1.65,
            1.0 / P[1, 1],
        )
        results.append(r)
    _summarise(results)


def test_kitti_yaw_convention():
    assert compass_to_kitti_yaw_rad(0.0) == pytest.approx(math.pi / 2)  # north = 90 deg CCW of east
    assert compass_to_kitti_yaw_rad(90.0) == pytest.approx(0.0)  # east
    assert compass_to_kitti_yaw_rad(-90.0) == pytest.approx(-math.pi)  # west (wrapped)
    for yaw in (-170.0, -45.0, 10.0, 135.0):
        back = kitti_yaw_rad_to_compass(compass_to_kitti_yaw_rad(yaw))
        assert float(angle_error_deg(torch.tensor(back), torch.tensor(yaw))) < 1e-9


def test_columns_must_share_azimuth():
    d = np.zeros((4, 3, 3))
    d[..., 1] = 1.0
    d[1, 0, 0] = 0.5  # a tilted column
    with pytest.raises(ValueError, match="azimuth"):
        column_directions(d / np.linalg.norm(d, axis=-1, keepdims=True))


def test_cli_rejects_unknown_preset(tmp_path, capsys):
    from geosem.cli import main

    assert main(["synth", "--preset", "huge", "--out", str(tmp_path)]) == 2
    assert "known: tiny, demo, study, wide, bench" in capsys.readouterr().err


def test_regeneration_clears_only_own_folders(tmp_path):
    from geosem.data.synth.generate import _check_ours, _fresh_root

    own = tmp_path / "VIGOR"
    _fresh_root(own)
    (own / "stale.jpg").write_bytes(b"x")
    _check_ours(own)  # ours (marker): a regeneration may replace it
    assert (own / ".geosem_synth").is_file()
    foreign = tmp_path / "KITTI"
    foreign.mkdir()
    (foreign / "real.png").write_bytes(b"x")
    with pytest.raises(ValueError, match="not written by `geosem synth`"):
        _check_ours(foreign)
    assert (foreign / "real.png").exists()
