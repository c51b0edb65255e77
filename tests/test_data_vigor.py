"""VIGOR loader: real label lines, Web-Mercator agreement, splits, resolution, roll labels."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from data_fixtures import VIGOR_LABELS, data_cfg, make_vigor

from geosem.data.build import build_dataset
from geosem.data.vigor import CITY_MPP_640, pano_latlon, read_label_file, tile_latlon, val_split
from geosem.geometry import latlon_to_world_px, mercator_mpp, roll_yaw_deg, vigor_offset_to_rowcol, wrap_deg

LABEL_FILES = sorted(VIGOR_LABELS.glob("*/same_area_balanced_*__corrected.txt"))


@pytest.fixture(scope="module")
def vroot(tmp_path_factory):
    return make_vigor(tmp_path_factory.mktemp("vigor"))


def test_real_label_lines_parse():
    assert len(LABEL_FILES) == 6
    for f in LABEL_FILES:
        lines = read_label_file(f)
        assert len(lines) == 150
        for pano, tiles in lines:
            assert pano.endswith(",.jpg") and len(tiles) == 4
            assert all(t[0].startswith("satellite_") and t[0].endswith(".png") for t in tiles)


@pytest.mark.parametrize("path", LABEL_FILES, ids=lambda p: f"{p.parent.name}-{p.stem}")
def test_offsets_agree_with_web_mercator(path):
    """Camera pixel from the label vs from the lat/lon in the two file names (zoom 20)."""
    err, err_flipped = [], []
    for pano, tiles in read_label_file(path):
        pr, pc = latlon_to_world_px(*pano_latlon(pano), 20)
        for sat, dr, dc in tiles:
            tr, tc = latlon_to_world_px(*tile_latlon(sat), 20)
            want = np.array([320 + pr - tr, 320 + pc - tc])
            err.append(np.array(vigor_offset_to_rowcol(dr, dc, 640)) - want)
            err_flipped.append(np.array(vigor_offset_to_rowcol(dr, -dc, 640)) - want)
    err = np.abs(np.array(err))
    assert err.mean() < 2.5, err.mean(0)  # about 1-2 px (integer offsets, 6-decimal lat/lon)
    assert np.median(err) < 2.0
    assert np.abs(np.array(err_flipped)).mean() > 50  # the sign convention matters


def test_mpp_table_matches_mercator():
    for city, mpp in CITY_MPP_640.items():
        lat = {"NewYork": 40.7, "Seattle": 47.6, "SanFrancisco": 37.77, "Chicago": 41.88}[city]
        assert abs(mercator_mpp(lat, 20) - mpp) / mpp < 0.01


def test_val_split_is_seeded_disjoint_and_complete():
    tr, va = val_split(100, 0.2, 0, "train"), val_split(100, 0.2, 0, "val")
    assert len(va) == 20 and len(tr) == 80
    assert set(tr).isdisjoint(va) and set(tr) | set(va) == set(range(100))
    assert np.array_equal(va, val_split(100, 0.2, 0, "val"))
    assert not np.array_equal(va, val_split(100, 0.2, 1, "val"))


def test_same_and_cross_area_splits(vroot):
    cfg = data_cfg(root=str(vroot), grd_size=[32, 64], sat_size=[64, 64], orientation="known")
    n = {s: len(build_dataset(cfg, s)) for s in ("train", "val", "test")}
    assert n == {"train": 6, "val": 2, "test": 8}  # 4 train lines per city -> 80/20
    ny = build_dataset(data_cfg(root=str(vroot), cities=["NewYork"]), "test")
    assert {ny.items[i][0] for i in range(len(ny))} == {"NewYork"}
    cross = data_cfg(root=str(vroot), area="cross", train_cities=["NewYork"], test_cities=["Seattle"])
    assert len(build_dataset(cross, "test")) == 8  # pano_label_balanced of Seattle: 8 lines
    assert len(build_dataset(cross, "train")) + len(build_dataset(cross, "val")) == 8


def test_semi_positives_are_extra_samples(vroot):
    cfg = data_cfg(root=str(vroot), positives_only=False, orientation="known")
    ds = build_dataset(cfg, "test")
    assert len(ds) == 32
    ids = [ds.describe(i).sample_id for i in range(4)]
    assert ids[0].count("#") == 0 and ids[1].endswith("#semi1") and ids[3].endswith("#semi3")
    line = (vroot / "splits__corrected/NewYork/same_area_balanced_test__corrected.txt").read_text().split()
    m = ds.describe(2)
    assert m.sat_rel.endswith(line[7])
    np.testing.assert_allclose(m.rowcol_native(), vigor_offset_to_rowcol(float(line[8]), float(line[9]), 128))


def test_sample_values_known_orientation(vroot):
    cfg = data_cfg(root=str(vroot), grd_size=[32, 64], sat_size=[64, 64], orientation="known")
    ds = build_dataset(cfg, "test")
    s = ds[0]
    line = (vroot / "splits__corrected/NewYork/same_area_balanced_test__corrected.txt").read_text().split()
    dr, dc = float(line[2]), float(line[3])  # -139, -34
    mpp_native = CITY_MPP_640["NewYork"] * 640 / 128
    assert s["grd"].shape == (3, 32, 64) and s["sat"].shape == (3, 64, 64)
    assert s["grd"].dtype == torch.uint8 and s["sat"].dtype == torch.uint8  # float32 on the device
    assert s["grd"].max() > 1  # 0..255, not [0, 1]
    assert s["camera"] == "equirect" and s["sample_id"] == "NewYork/" + line[0].split(",")[0]
    np.testing.assert_allclose(s["gt_rowcol_px"], [(320 + dr) / 5, (320 - dc) / 5], atol=1e-4)
    np.testing.assert_allclose(s["gt_xy_m"], [-dc / 5 * mpp_native, -dr / 5 * mpp_native], rtol=1e-5)
    assert float(s["sat_mpp"]) == pytest.approx(mpp_native * 2)
    assert float(s["gt_yaw_deg"]) == 0.0 and int(s["sat_native_px"]) == 128
    assert float(s["cam_height_m"]) == 2.5 and torch.all(s["K"] == 0)


def test_unknown_city_uses_mercator_of_the_tile(vroot):
    cfg = data_cfg(root=str(vroot), city_mpp={"NewYork": 0.2})
    ds = build_dataset(cfg, "test")
    assert ds.mpp_native("NewYork", "satellite_40.7_-73.9.png", 640) == 0.2
    want = mercator_mpp(10.0, 20) * 2
    assert ds.mpp_native("Elsewhere", "satellite_10.0_5.0.png", 320) == pytest.approx(want)
    ds.cfg = data_cfg(root=str(vroot), mpp_override=0.5)
    assert ds.mpp_native("NewYork", "satellite_40.7_-73.9.png", 128) == 0.5


def _read_roll(rolled: torch.Tensor, ref: torch.Tensor) -> int:
    hits = [k for k in range(ref.shape[-1]) if torch.equal(torch.roll(ref, -k, dims=-1), rolled)]
    assert len(hits) == 1
    return hits[0]


def test_unknown_orientation_label_is_the_applied_roll(vroot):
    known = build_dataset(data_cfg(root=str(vroot), grd_size=[32, 64], orientation="known"), "test")
    unk = build_dataset(data_cfg(root=str(vroot), grd_size=[32, 64], orientation="unknown"), "test")
    rolls = []
    for i in range(len(unk)):
        s, ref = unk[i], known[i]
        k = _read_roll(s["grd"], ref["grd"])
        rolls.append(k)
        assert float(s["gt_yaw_deg"]) == float(np.float32(wrap_deg(roll_yaw_deg(k, 64))))
        assert torch.equal(s["gt_xy_m"], ref["gt_xy_m"])
        assert torch.equal(unk[i]["grd"], s["grd"])  # test split: fixed per sample
    assert len(set(rolls)) > 1


def test_train_rolls_are_random_per_load(vroot):
    ds = build_dataset(data_cfg(root=str(vroot), grd_size=[32, 64], orientation="unknown"), "train")
    torch.manual_seed(0)
    yaws = {float(ds[0]["gt_yaw_deg"]) for _ in range(8)}
    assert len(yaws) > 1


def test_dressd_is_vigor_layout_configured_by_cities_and_resolution(vroot):
    from geosem.data.io import DataError

    cfg = data_cfg(dataset="dressd", root=str(vroot), cities=["Seattle"], tile_zoom=18, orientation="known")
    ds = build_dataset(cfg, "test")
    m = ds.describe(0)
    assert m.city == "Seattle" and len(ds) == 4
    lat = tile_latlon(m.sat_rel.split("/")[-1])[0]
    assert m.mpp_native == pytest.approx(mercator_mpp(lat, 18) * 640 / 128)  # no built-in table
    ds = build_dataset(data_cfg(dataset="dressd", root=str(vroot), mpp_override=0.3), "test")
    assert ds.describe(0).mpp_native == 0.3
    with pytest.raises(DataError, match="needs data.test_cities .*DReSS.s code uses"):
        build_dataset(data_cfg(dataset="dressd", root=str(vroot), area="cross"), "test")
    cross = data_cfg(dataset="dressd", root=str(vroot), area="cross", train_cities=["Seattle"],
                     test_cities=["NewYork"])
    assert {it[0] for it in build_dataset(cross, "test").items} == {"NewYork"}
