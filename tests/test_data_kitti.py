"""KITTI loader: real split lines, heading convention, how the noise enters the pose, tile warp."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from data_fixtures import KITTI_SPLITS, data_cfg, make_kitti

from geosem.data.build import build_dataset
from geosem.data.kitti import (
    CAM_FROM_GPS_RF,
    KITTI_MPP_512,
    compass_from_enu_heading,
    kitti_pose,
    read_heading,
    read_split,
)
from geosem.geometry import PinholeCamera, SatelliteCanvas


@pytest.fixture(scope="module")
def kroot(tmp_path_factory):
    return make_kitti(tmp_path_factory.mktemp("kitti"))


def kcfg(root, **kw):
    kw = {"grd_size": [32, 128], "sat_size": [64, 64], **kw}
    return data_cfg(dataset="kitti", root=str(root), **kw)


def test_real_split_lines_parse():
    train = read_split(KITTI_SPLITS / "train_files.txt", with_noise=False)
    assert len(train) == 60 and train[0] == ("2011_09_26", "2011_09_26_drive_0002_sync", "0000000048", None)
    for name in ("test1_files.txt", "test2_files.txt"):
        test = read_split(KITTI_SPLITS / name, with_noise=True)
        assert len(test) == 60
        noise = np.array([t[3] for t in test])
        assert noise.shape == (60, 3) and np.all(np.abs(noise) <= 1)
    assert read_split(KITTI_SPLITS / "test1_files.txt", True)[0][3] == (-0.3455326, -0.9653194, -0.0077375486)


@pytest.mark.parametrize("heading,yaw", [(0.0, 90.0), (math.pi / 2, 0.0), (math.pi, -90.0),
                                         (-math.pi / 2, -180.0), (math.pi / 4, 45.0)])
def test_enu_heading_to_compass_yaw(heading, yaw):
    assert compass_from_enu_heading(heading) == pytest.approx(yaw, abs=1e-9)


def _heading(kroot, sample_id):
    date, drive, frame = sample_id.split("/")
    oxts = kroot / "raw_data" / date / drive / "oxts" / "data" / f"{frame}.txt"
    return compass_from_enu_heading(read_heading(oxts))


def _expected_xy(psi_deg, dx, dy, S):
    """Independent formula: forward = (sin, cos), right = (cos, -sin) in (east, north)."""
    p = math.radians(psi_deg)
    fwd, right = np.array([math.sin(p), math.cos(p)]), np.array([math.cos(p), -math.sin(p)])
    return (CAM_FROM_GPS_RF[0] - dy * S) * right + (CAM_FROM_GPS_RF[1] + dx * S) * fwd


@pytest.mark.parametrize("psi", [0.0, 37.0, -120.0])
def test_noise_enters_north_up_pose(psi):
    noise = (0.5, -0.25, 0.3)
    out = kitti_pose(psi, noise, 20.0, 10.0, "north_up", round_m=0.4)
    np.testing.assert_allclose(out["xy_m"], _expected_xy(psi, *noise[:2], 20.0), atol=0.2 + 1e-5)
    assert out["yaw_deg"] == pytest.approx(psi, abs=1e-4)  # the tile is north-up: true heading
    assert out["prior_yaw_deg"] == pytest.approx(psi + 3.0, abs=1e-4)
    # the window shift is whole input pixels and the label uses the applied shift
    centre = np.array(out["warp"][1:])
    np.testing.assert_allclose(centre / 0.4, np.round(centre / 0.4), atol=1e-4)
    np.testing.assert_allclose(np.array(out["xy_m"]) + centre, _expected_xy(psi, 0, 0, 20.0), atol=1e-4)


def test_noise_enters_heading_up_pose():
    psi, noise = 37.0, (0.5, -0.25, 0.3)
    out = kitti_pose(psi, noise, 20.0, 10.0, "heading_up", round_m=0.4)
    a = math.radians(psi + 3.0)  # the prior heading points up in the presented tile
    v = _expected_xy(psi, *noise[:2], 20.0)
    right, fwd = np.array([math.cos(a), -math.sin(a)]), np.array([math.sin(a), math.cos(a)])
    np.testing.assert_allclose(out["xy_m"], [v @ right, v @ fwd], atol=1e-4)
    assert out["yaw_deg"] == pytest.approx(-3.0, abs=1e-4) and out["prior_yaw_deg"] == pytest.approx(0.0)


def test_splits_and_fixed_test_offsets(kroot):
    n = {s: len(build_dataset(kcfg(kroot), s)) for s in ("train", "val", "test1", "test2", "test")}
    assert n == {"train": 2, "val": 1, "test1": 3, "test2": 3, "test": 3}
    assert build_dataset(kcfg(kroot, area="cross"), "test").split == "test2"
    ds = build_dataset(kcfg(kroot), "test1")
    m = ds.describe(0)
    date, drive, frame = "2011_10_03", "2011_10_03_drive_0042_sync", "0000000939"
    assert m.sample_id == f"{date}/{drive}/{frame}" and m.city == date
    psi = _heading(kroot, m.sample_id)
    mpp_in = KITTI_MPP_512 * 512 / 64
    want = _expected_xy(psi, -0.3455326, -0.9653194, 20.0)
    np.testing.assert_allclose(m.xy_m, want, atol=mpp_in / 2 + 1e-4)
    assert m.extra["prior_yaw_deg"] == pytest.approx(psi - 0.077375486, abs=1e-4)
    assert m.mpp_native == pytest.approx(KITTI_MPP_512 * 4)


def test_sample_dict_and_intrinsics(kroot):
    s = build_dataset(kcfg(kroot), "test1")[0]
    assert s["camera"] == "pinhole" and s["grd"].shape == (3, 32, 128)
    assert float(s["cam_height_m"]) == pytest.approx(1.65)
    K = torch.tensor([[721.5377, 0, 609.5593], [0, 721.5377, 172.854], [0, 0, 1]])
    want = PinholeCamera(K, 75, 248).scaled(32, 128).K
    torch.testing.assert_close(s["K"], want)
    assert "prior_yaw_deg" in s


def test_train_noise_random_val_fixed(kroot):
    tr = build_dataset(kcfg(kroot), "train")
    torch.manual_seed(0)
    assert len({tuple(tr[0]["gt_xy_m"].tolist()) for _ in range(5)}) > 1
    va = build_dataset(kcfg(kroot), "val")
    assert torch.equal(va[0]["gt_xy_m"], va[0]["gt_xy_m"])


@pytest.mark.parametrize("mode", ["north_up", "heading_up"])
def test_presented_tile_shows_the_camera_where_the_label_says(kroot, mode):
    """The native tile encodes (col, row) in (R, G); the presented pixel at gt_xy_m must show
    the native pixel at the camera's true position (GPS + R(psi) (0.26, 1.08))."""
    ds = build_dataset(kcfg(kroot, kitti_tile=mode, sat_size=[128, 128], rot_range_deg=30.0), "test1")
    for i in range(len(ds)):
        s, m = ds[i], ds.describe(i)
        rc = SatelliteCanvas(128, 128, float(s["sat_mpp"])).to_pixels(s["gt_xy_m"].double())
        pix = s["sat"][:, int(rc[0]), int(rc[1])].float()  # uint8 0..255
        cam_xy = torch.tensor(_expected_xy(_heading(kroot, m.sample_id), 0, 0, 20.0))
        cam_nat = SatelliteCanvas(128, 128, m.mpp_native).to_pixels(cam_xy)
        want = cam_nat.flip(0) * 255 / 128  # (col, row) -> (R, G)
        assert torch.all((pix[:2] - want).abs() < 4.5), (pix, want)
