"""`geosem targets` end to end with tiny random teachers saved to disk (the real loading paths)."""

from __future__ import annotations

import sys

import cv2
import numpy as np
import pytest

from geosem.cli import main
from geosem.data import targets as T
from geosem.teachers import tiny

PANOS = ["NewYork/panorama/p0,40.7,-74.0,.jpg", "NewYork/panorama/p1,40.7,-74.0,.jpg",
         "Seattle/panorama/p2,47.6,-122.3,.jpg"]
TILES = ["NewYork/satellite/satellite_40.7_-74.0.png", "Seattle/satellite/satellite_47.6_-122.3.png"]
FRAMES = ["raw_data/2011_09_26/2011_09_26_drive_0001_sync/image_02/data/0000000000.png",
          "raw_data/2011_09_26/2011_09_26_drive_0001_sync/image_02/data/0000000001.png"]


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(autouse=True)
def _env(tmp_path, monkeypatch):
    monkeypatch.setenv("GEOSEM_CACHE", str(tmp_path / "hash_cache"))
    for var in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "LOCAL_WORLD_SIZE"):
        monkeypatch.delenv(var, raising=False)


def _write_images(root, rels, hw, seed=0):
    rng = np.random.default_rng(seed)
    for rel in rels:
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(root / rel), rng.integers(0, 255, (*hw, 3), dtype=np.uint8))


@pytest.fixture
def vigor(tmp_path):
    root = tmp_path / "VIGOR"
    _write_images(root, PANOS, (32, 64))
    _write_images(root, TILES, (40, 40))
    return root


@pytest.fixture
def kitti(tmp_path):
    root = tmp_path / "KITTI"
    _write_images(root, FRAMES, (24, 80))
    calib = root / "raw_data/2011_09_26/calib_cam_to_cam.txt"
    calib.write_text("P_rect_02: 40.0 0 39.5 0 0 40.0 11.5 0 0 0 1 0\n")
    return root


@pytest.fixture(scope="module")
def dav2_weights(tmp_path_factory):
    return tiny.save_tiny_dav2(tmp_path_factory.mktemp("dav2"))


@pytest.fixture(scope="module")
def sam3_weights(tmp_path_factory):
    return tiny.save_tiny_sam3(tmp_path_factory.mktemp("sam3"))


@pytest.fixture
def da2(tmp_path):
    src, weights = tiny.save_fake_da2(tmp_path / "DA-2")
    yield src, weights
    for name in [m for m in sys.modules if m == "da2" or m.startswith("da2.")]:
        del sys.modules[name]
    if str(src) in sys.path:
        sys.path.remove(str(src))


def _dav2_sat(weights) -> list[str]:
    return ["--dataset", "vigor", "--teacher", "dav2", "--weights", str(weights), "--input-size", "56", "56"]


def _targets(root, *args) -> int:
    return main(["targets", "--root", str(root), "--device", "cpu", "--no-progress", *args])


def _load_all(root, kind, rels):
    """Every file through the loader's path: read_target checked against the manifest hash."""
    man = T.read_manifest(root / "targets", kind)
    assert man["n_files"] == len(rels)
    return [T.read_target(root / "targets", kind, rel, expect_hash=man["config_hash"]) for rel in rels]


def test_dav2_satellite_height(vigor, dav2_weights, capsys):
    assert _targets(vigor, "--dataset", "vigor", "--teacher", "dav2", "--weights", str(dav2_weights),
                    "--input-size", "70", "70", "--store-size", "20", "20") == 0
    for t in _load_all(vigor, "sat_height", TILES):
        assert t["height"].shape == (20, 20) and 0 <= t["height"].min() and t["height"].max() <= 1
        assert t["height"].max() > 0.5 and np.all(np.diff(t["raw_percentiles"]) >= 0)
    assert "2 written" in capsys.readouterr().out
    prov = T.read_target_provenance(vigor / "targets", "sat_height", TILES[0])
    assert prov.producer == "depth-anything-v2" and prov.input_size == [70, 70]
    assert len(prov.weights_sha256) == 64


def test_resume_skips_and_foreign_config_refused(vigor, dav2_weights, capsys):
    args = _dav2_sat(dav2_weights)
    assert _targets(vigor, *args) == 0
    path = T.target_path(vigor / "targets", "sat_height", TILES[0])
    mtime = path.stat().st_mtime_ns
    capsys.readouterr()
    assert _targets(vigor, *args) == 0
    assert "0 written, 2 already present" in capsys.readouterr().out and path.stat().st_mtime_ns == mtime
    other = args[:-2] + ["70", "70"]
    assert _targets(vigor, *other) == 2
    err = capsys.readouterr().err
    assert "another configuration" in err and "input_size" in err and "--allow-foreign" in err
    old_hash = T.read_manifest(vigor / "targets", "sat_height")["config_hash"]
    assert _targets(vigor, *other, "--allow-foreign") == 0
    assert "2 written" in capsys.readouterr().out
    with pytest.raises(ValueError, match="foreign target"):
        T.read_target(vigor / "targets", "sat_height", TILES[0], expect_hash=old_hash)


def test_two_shards_merge_the_manifest(vigor, dav2_weights, monkeypatch, capsys):
    args = _dav2_sat(dav2_weights)
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("TORCHELASTIC_RUN_ID", "t1")
    for rank in (0, 1):
        monkeypatch.setenv("RANK", str(rank))
        monkeypatch.setenv("LOCAL_RANK", str(rank))
        assert _targets(vigor, *args) == 0
        out = capsys.readouterr().out
        assert "1 written" in out and (("manifest written" in out) == (rank == 1))
    _load_all(vigor, "sat_height", TILES)
    assert not list((vigor / "targets" / "sat_height").glob(".shard-*"))


def test_sam3_panorama_and_satellite(vigor, sam3_weights, tmp_path):
    w = str(sam3_weights)
    prompts = tmp_path / "prompts.yaml"
    prompts.write_text("paved: [road]\nbuilding: [house]\nvegetation: [tree]\n")
    assert _targets(vigor, "--dataset", "vigor", "--teacher", "sam3", "--weights", w, "--tiles", "3",
                    "--store-size", "16", "32", "--prompts", str(prompts)) == 0
    assert _targets(vigor, "--dataset", "vigor", "--teacher", "sam3", "--weights", w, "--view", "sat") == 0
    for kind, rels, shape in (("grd_sem", PANOS, (3, 16, 32)), ("sat_sem", TILES, (3, 512, 512))):
        for t in _load_all(vigor, kind, rels):
            p = t["probs"].astype(np.float32)
            assert p.shape == shape and p.min() >= 0 and p.sum(0).max() <= 1.0 + 2e-3 and p.max() > 0
    prov = T.read_target_provenance(vigor / "targets", "grd_sem", PANOS[0])
    assert prov.prompts == {"paved": ["road"], "building": ["house"], "vegetation": ["tree"]}
    assert prov.extra["tiles"] == 3 and prov.input_size == [224, 224]
    sat = T.read_target_provenance(vigor / "targets", "sat_sem", TILES[0])
    assert sat.prompts["paved"] == ["road", "sidewalk", "pavement", "parking lot"]


def test_sam3_prompt_batches_agree(sam3_weights):
    from geosem.teachers.base import TeacherOptions, build_teacher

    img = np.random.default_rng(0).integers(0, 255, (40, 40, 3), dtype=np.uint8)
    maps = []
    for batch in (1, 4, 16):
        opts = TeacherOptions(view="sat", camera="satellite", weights=str(sam3_weights), prompt_batch=batch)
        maps.append(build_teacher("sam3", opts).segment_square(img))
    np.testing.assert_allclose(maps[0], maps[1], atol=2e-2)
    np.testing.assert_allclose(maps[0], maps[2], atol=2e-2)


def test_da2_from_source_path(vigor, da2):
    src, weights = da2
    assert _targets(vigor, "--dataset", "vigor", "--teacher", "da2", "--weights", str(weights),
                    "--source", str(src), "--input-size", "32", "64", "--store-size", "16", "32") == 0
    for t in _load_all(vigor, "grd_depth", PANOS):
        assert t["depth_m"].shape == (16, 32) and t["scale"][0] > 0 and t["valid"].any()
        assert (t["depth_m"][t["valid"] == 0] == 0).all() and t["depth_m"].max() <= 100.0
    prov = T.read_target_provenance(vigor / "targets", "grd_depth", PANOS[0])
    assert prov.producer == "da2-spherevit" and prov.extra["cam_height_m"] == 2.5


def test_dav2_kitti_pinhole_depth(kitti, dav2_weights):
    assert _targets(kitti, "--dataset", "kitti", "--teacher", "dav2", "--view", "grd",
                    "--weights", str(dav2_weights), "--input-size", "28", "84") == 0
    for t in _load_all(kitti, "grd_depth", FRAMES):
        assert t["depth_m"].shape == (24, 80) and t["scale"][0] > 0  # stored at the native size
    prov = T.read_target_provenance(kitti / "targets", "grd_depth", FRAMES[0])
    assert prov.extra["cam_height_m"] == 1.65


def _err(capsys) -> str:
    return capsys.readouterr().err


def test_bad_inputs(vigor, kitti, dav2_weights, sam3_weights, da2, tmp_path, monkeypatch, capsys):
    from geosem.teachers import weights

    src, da2_w = da2
    base = ["--dataset", "vigor", "--teacher"]
    assert _targets(vigor, *base, "dav2", "--weights", str(tmp_path / "none")) == 2
    assert "does not exist" in _err(capsys)
    assert _targets(vigor, *base, "sam3", "--weights", str(dav2_weights)) == 2
    assert "model_type 'depth_anything', expected one of ['sam3', 'sam3_video']" in _err(capsys)
    monkeypatch.setattr(weights, "_installed", lambda name: False)
    assert _targets(vigor, *base, "sam3", "--weights", str(sam3_weights)) == 2
    assert "pip install 'geosem[models]'" in _err(capsys)
    monkeypatch.undo()
    monkeypatch.setenv("GEOSEM_CACHE", str(tmp_path / "hash_cache"))
    assert _targets(vigor, *base, "da2", "--weights", str(da2_w), "--source", str(tmp_path / "nosrc")) == 2
    assert "github.com/EnVision-Research/DA-2" in _err(capsys)
    assert _targets(vigor, *base, "da2", "--weights", str(da2_w), "--source", str(src),
                    "--entry", "da2.model.spherevit:Nope") == 2
    assert "has no attribute 'Nope'" in _err(capsys)
    assert _targets(kitti, "--dataset", "kitti", "--teacher", "da2", "--weights", str(da2_w),
                    "--source", str(src)) == 2
    assert "is for panoramas" in _err(capsys)
    (vigor / TILES[1]).write_bytes(b"not a png")
    args = [*base, "dav2", "--weights", str(dav2_weights), "--input-size", "56", "56"]
    assert _targets(vigor, *args) == 2
    assert "satellite_47.6_-122.3.png: cannot decode the image" in _err(capsys)
    assert _targets(vigor, *args, "--skip-bad") == 0  # the first tile was written before the failure
    assert "0 written, 1 already present, 1 unreadable" in capsys.readouterr().out


@pytest.fixture(scope="module")
def synth_vigor(tmp_path_factory):
    synth = pytest.importorskip("geosem.data.synth")
    out = tmp_path_factory.mktemp("synth")
    synth.generate("tiny", out, seed=0, datasets=("vigor",), progress=False)
    return out / "VIGOR"


def test_scale_rule_on_the_renderers_exact_depth(synth_vigor):
    """Relative depth = exact synthetic depth times an unknown factor -> metric depth back."""
    from geosem.teachers.base import ImageMeta, TeacherOptions
    from geosem.teachers.da2 import DA2Teacher
    from geosem.teachers.walk import list_images

    items = list_images("vigor", synth_vigor, "grd")[:4]
    errs = []
    for i, item in enumerate(items):
        exact = T.read_target(synth_vigor / "targets", "grd_depth", item.meta.relpath)
        ok = exact["valid"] > 0
        k = 0.01 * (i + 1)
        t = DA2Teacher.__new__(DA2Teacher)
        t.opts = TeacherOptions(view="grd", camera="equirect", weights="", max_depth_m=1e3, cam_height_m=2.5)
        t._rays = {}
        t.relative_depth = lambda img, ok=ok, exact=exact, k=k: np.where(ok, exact["depth_m"], 1e6) * k
        meta = ImageMeta(item.meta.relpath, "grd", "equirect", 2.5)
        got = t.predict(np.zeros((*ok.shape, 3), np.uint8), meta)
        d = got["grd_depth"]
        both = ok & (d["valid"] > 0)
        assert both.sum() > 0.9 * ok.sum()
        errs.append(np.median(np.abs(d["depth_m"][both] - exact["depth_m"][both]) / exact["depth_m"][both]))
    assert max(errs) < 0.02, errs


def test_teacher_on_synthetic_set_beside_its_exact_targets(synth_vigor, dav2_weights, tmp_path, capsys):
    args = _dav2_sat(dav2_weights)
    assert _targets(synth_vigor, *args) == 2  # <root>/targets holds the synthetic-exact targets
    assert "producer: 'synthetic-exact' != 'depth-anything-v2'" in capsys.readouterr().err
    out = tmp_path / "teacher_targets"
    assert _targets(synth_vigor, *args, "--targets-dir", str(out)) == 0
    from geosem.teachers.walk import list_images

    rels = [i.meta.relpath for i in list_images("vigor", synth_vigor, "sat")]
    man = T.read_manifest(out, "sat_height")
    assert man["n_files"] == len(rels) == 18
    for rel in rels:
        t = T.read_target(out, "sat_height", rel, expect_hash=man["config_hash"])
        assert t["height"].shape == (512, 512)
