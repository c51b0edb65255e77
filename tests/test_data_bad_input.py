"""Bad input gets a clear DataError naming the file / line and the expectation, or a counted skip."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from data_fixtures import data_cfg, make_kitti, make_vigor

from geosem.data.build import build_dataset
from geosem.data.io import DataError


@pytest.fixture()
def vroot(tmp_path):
    return make_vigor(tmp_path, n=3)


def cfg(root, **kw):
    return data_cfg(root=str(root), grd_size=[32, 64], sat_size=[32, 32], orientation="known", **kw)


def _test_file(vroot, city="NewYork"):
    return vroot / "splits__corrected" / city / "same_area_balanced_test__corrected.txt"


def _pano(vroot, i=0, city="NewYork"):
    return vroot / city / "panorama" / _test_file(vroot, city).read_text().splitlines()[i].split()[0]


def _tile(vroot, i=0, city="NewYork"):
    return vroot / city / "satellite" / _test_file(vroot, city).read_text().splitlines()[i].split()[1]


def test_truncated_image(vroot):
    p = _pano(vroot)
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(DataError, match=rf"{p.name}.*truncated JPEG"):
        build_dataset(cfg(vroot), "test")[0]


def test_corrupt_image(vroot):
    p = _tile(vroot)
    p.write_bytes(b"this is not an image" * 10)
    with pytest.raises(DataError, match=rf"{p.name}.*not a PNG or JPEG"):
        build_dataset(cfg(vroot), "test")[0]


def test_corrupt_pixels_after_a_valid_header(vroot):
    p = _tile(vroot)
    data = bytearray(p.read_bytes())
    data[40:-12] = bytes(len(data) - 52)  # keep the header and the IEND trailer, zero the pixels
    p.write_bytes(bytes(data))
    with pytest.raises(DataError, match=rf"{p.name}.*corrupt PNG"):
        build_dataset(cfg(vroot), "test")[0]


def test_missing_tile(vroot):
    p = _tile(vroot)
    p.unlink()
    with pytest.raises(DataError, match=rf"{p.name}: image file not found"):
        build_dataset(cfg(vroot), "test")[0]


@pytest.mark.parametrize("edit,match", [
    (lambda f: " ".join(f[:10]), r":2: expected 13 space-separated fields .* got 10"),
    (lambda f: " ".join(f[:2] + ["abc"] + f[3:]), r":2: offsets of tile 0 must be numbers, got 'abc'"),
])
def test_malformed_label_lines(vroot, edit, match):
    path = _test_file(vroot)
    lines = path.read_text().splitlines()
    lines[1] = edit(lines[1].split())
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match=rf"{path.name}{match}"):
        build_dataset(cfg(vroot), "test")
    ds = build_dataset(cfg(vroot, skip_bad_samples=True), "test")  # skipped and counted
    assert len(ds) == 5 and len(ds.bad_lines) == 1 and path.name in ds.bad_lines[0]


def test_unknown_city_lists_known_ones(vroot):
    with pytest.raises(DataError, match="unknown cities \\['Atlantis'\\].*known: NewYork, Seattle"):
        build_dataset(cfg(vroot, cities=["Atlantis"]), "test")


def test_wrong_layout_names_the_expected_folder(vroot, tmp_path):
    with pytest.raises(DataError, match="expected the label folder .*splits_new"):
        build_dataset(cfg(vroot, label_root="splits_new"), "test")
    shutil.rmtree(vroot / "Seattle" / "satellite")
    with pytest.raises(DataError, match="expected folder .*Seattle/satellite"):
        build_dataset(cfg(vroot), "test")
    with pytest.raises(DataError, match="expected folder .*raw_data"):
        build_dataset(data_cfg(dataset="kitti", root=str(vroot)), "train")
    with pytest.raises(DataError, match="does not exist"):
        build_dataset(cfg(tmp_path / "nowhere"), "test")


def test_skip_bad_samples_counts_and_replaces_deterministically(vroot):
    _tile(vroot, 1).unlink()
    ds = build_dataset(cfg(vroot, skip_bad_samples=True), "test")
    s = ds[1]
    assert s["sample_id"] == ds.describe(2).sample_id  # replaced by the next sample
    assert list(ds.bad_samples) == [1] and "image file not found" in ds.bad_samples[1]
    np.testing.assert_array_equal(ds[1]["sat"].numpy(), s["sat"].numpy())


def test_kitti_malformed_split_and_oxts(tmp_path):
    kroot = make_kitti(tmp_path, n=2)
    path = kroot / "test1_files.txt"
    path.write_text(path.read_text().splitlines()[0] + "\nfoo.png 0.1 0.2\n")
    kc = data_cfg(dataset="kitti", root=str(kroot), grd_size=[32, 64], sat_size=[32, 32])
    with pytest.raises(DataError, match="test1_files.txt:2: expected 4 field"):
        build_dataset(kc, "test1")
    path.write_text(path.read_text().splitlines()[0].rsplit(" ", 1)[0] + " 1.5\n")
    with pytest.raises(DataError, match=r"test1_files.txt:1: dx dy dtheta must lie in \[-1, 1\]"):
        build_dataset(kc, "test1")
    ds = build_dataset(kc, "test2")
    date, drive, frame = ds.describe(0).sample_id.split("/")
    (kroot / "raw_data" / date / drive / "oxts" / "data" / f"{frame}.txt").write_text("1 2 3\n")
    with pytest.raises(DataError, match=f"{frame}.txt: expected an oxts line"):
        ds[0]


def test_missing_target_names_file_and_producer(vroot):
    ds = build_dataset(cfg(vroot), "test", need_targets={"grd_depth"})
    want = r"missing grd_depth target .*grd_depth/NewYork/panorama/.*\.safetensors.*geosem (targets|synth)"
    with pytest.raises(DataError, match=want):
        ds[0]
    with pytest.raises(ValueError, match="unknown target kinds"):
        build_dataset(cfg(vroot), "test", need_targets={"depth"})
