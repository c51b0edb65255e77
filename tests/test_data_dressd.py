"""DReSS-D: the tile's metric extent from its zoom and latitude, DReSS's city lists, check-data on
a synthetic DReSS-D-layout set (passes; a missing city is named with where it was looked for),
and the CPU-sized DReSS-D config training two steps."""

from __future__ import annotations

import math
import shutil

import pytest

from geosem.cli import main
from geosem.config import load_config
from geosem.data.build import build_dataset
from geosem.data.dressd import DRESS_CITIES, DRESS_CROSS_TEST, DRESS_CROSS_TRAIN
from geosem.data.io import DataError
from geosem.data.vigor import tile_latlon
from geosem.geometry import tile_extent_m, vigor_offset_to_rowcol

pytestmark = pytest.mark.slow  # the synthetic set takes 10-30 s to render on the shared machine

# latitude -> tile width (m) of a 224-px zoom-18 tile (docs/data.md "DReSS-D")
WIDTHS = {51.5074: 83.3, 49.2827: 87.3, 41.8781: 99.6, 35.6762: 108.7, -33.8688: 111.1, 25.0330: 121.2,
          -26.2041: 120.0, -22.9068: 123.2}


@pytest.fixture(scope="module")
def dressd_root(tmp_path_factory):
    from geosem.data.synth.generate import generate

    out = tmp_path_factory.mktemp("synth_dressd")
    generate("tiny", out, seed=0, datasets="dressd", progress=False)
    return out / "DReSS-D"


def _data(root, name="dressd_same_unknown_gs_fg2", **over):
    items = [f"data.root={root}", "data.grd_size=[32,64]", "data.sat_size=[64,64]"]
    items += [f"data.{k}={v}" for k, v in over.items()]
    return load_config(name, items).data


@pytest.mark.parametrize("lat", sorted(WIDTHS))
def test_tile_extent_is_224_zoom18_mercator_pixels_at_the_latitude(lat):
    mpp = 156543.03392 * math.cos(math.radians(lat)) / 2**18
    assert tile_extent_m(lat, 18, 224) == pytest.approx(224 * mpp)
    assert tile_extent_m(lat, 18, 224) == pytest.approx(WIDTHS[lat], abs=0.05)
    assert tile_extent_m(lat, 18, 224) / 71.0 > 1.15  # never the 71 m of the ground grid


def test_vigor_tiles_keep_their_640px_zoom20_extent():
    assert tile_extent_m(40.7128, 20, 640) == pytest.approx(0.113248 * 640, rel=2e-3)  # NewYork


def test_offsets_count_in_reference_pixels():
    assert vigor_offset_to_rowcol(0.0, 0.0, 64, 224) == (32.0, 32.0)
    # (112 + 56) 64 / 224, (112 + 28) 64 / 224
    assert vigor_offset_to_rowcol(56.0, -28.0, 64, 224) == (48.0, 40.0)
    assert vigor_offset_to_rowcol(10.0, 20.0, 320) == (165.0, 150.0)  # VIGOR: 640-px units


def test_the_paper_configs_carry_dresss_city_lists_and_tile_geometry():
    for name in ("dressd_same_unknown_gs_fg2", "dressd_cross_unknown_fg2_dagger",
                 "dressd_cross_unknown_viewbridge"):
        d = load_config(name).data
        assert list(d.cities) == DRESS_CITIES and len(DRESS_CITIES) == 8
        assert (list(d.train_cities), list(d.test_cities)) == (DRESS_CROSS_TRAIN, DRESS_CROSS_TEST)
        assert (d.tile_zoom, d.tile_ref_px, d.label_root) == (18, 224, "splits_new")


def test_each_tile_covers_its_latitudes_metres_whatever_its_stored_size(dressd_root):
    ds = build_dataset(_data(dressd_root), "test")
    seen = set()
    for i in range(len(ds)):
        m = ds.describe(i)
        lat = tile_latlon(m.sat_rel.split("/")[-1])[0]
        assert m.sat_native_px == 64  # the tiny preset stores 64-px tiles...
        extent = tile_extent_m(lat, 18, 224)  # ...of 224 reference pixels
        assert m.mpp_native * m.sat_native_px == pytest.approx(extent, rel=1e-9)
        seen.add(m.city)
    assert seen == set(DRESS_CITIES)


def test_check_data_passes_on_the_synthetic_dressd_set(dressd_root, capsys):
    for name in ("dressd_same_unknown_gs_fg2", "dressd_cross_unknown_gs_fg2"):
        rc = main(["check-data", "--config", name, f"data.root={dressd_root}"])
        out = capsys.readouterr().out
        assert rc == 0, out
        assert "OK: 0 error(s)" in out and "Vancouver" in out


def test_check_data_names_the_missing_city_and_where_it_looked(dressd_root, tmp_path, capsys):
    root = tmp_path / "DReSS-D"
    shutil.copytree(dressd_root, root)
    shutil.rmtree(root / "splits_new" / "Rio")
    (root / "splits_new" / "Tokyo" / "pano_label_balanced.txt").unlink()
    assert main(["check-data", "--config", "dressd_cross_unknown_gs_fg2", f"data.root={root}"]) == 1
    out = capsys.readouterr().out
    assert f"Rio: no folder {root / 'splits_new' / 'Rio'}" in out  # the test split
    assert "Tokyo:" in out and "pano_label_balanced.txt" in out  # the train split
    with pytest.raises(DataError, match=r"needs data.train_cities .*Chicago"):
        build_dataset(_data(root, "dressd_cross_unknown_gs_fg2", train_cities="[]"), "train")


def test_cpu_dressd_config_trains_two_steps(dressd_root, tmp_path):
    run = tmp_path / "run"
    args = ["train", "--config", "synth_dressd_gs_fg2", "--run-dir", str(run), f"data.root={dressd_root}",
            "data.num_workers=0", "train.global_batch=2", "train.max_steps=2", "train.val_every=-1",
            "train.image_every=0", "train.ckpt_every=0", "train.progress=false"]
    assert main(args) == 0
    assert (run / "checkpoints").is_dir()
