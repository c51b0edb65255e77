"""Teachers, model-free parts: scale rule, tiling/stitching, walker, weights hashing, registry."""

from __future__ import annotations

import numpy as np
import pytest

from geosem.teachers import scale, tiling, walk, weights
from geosem.teachers.base import ImageMeta, TeacherOptions, build_teacher
from geosem.teachers.sam3 import CLASSES, combine, load_prompts

CAM_H = 2.5


def _true_pano_depth(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Radial depth of a flat road at z = -2.5 m plus a wall y = 6 m (z up to +5 m); sky is inf."""
    d = scale.equirect_rays(h, w)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ground = np.where(d[..., 2] < -1e-6, CAM_H / -d[..., 2], np.inf)
        t_wall = np.where(d[..., 1] > 1e-6, 6.0 / d[..., 1], np.inf)
    z_wall = t_wall * d[..., 2]
    t_wall = np.where((z_wall >= -CAM_H) & (z_wall <= 5.0), t_wall, np.inf)
    return np.minimum(t_ground, t_wall), d


def _da2_with_depth(rel: np.ndarray):
    """A DA2Teacher whose network is replaced by a fixed relative depth (exercises predict())."""
    from geosem.teachers.da2 import DA2Teacher

    t = DA2Teacher.__new__(DA2Teacher)
    t.opts = TeacherOptions(view="grd", camera="equirect", weights="", max_depth_m=100.0, cam_height_m=CAM_H)
    t._rays = {}
    t.relative_depth = lambda img: rel
    return t


def test_scale_recovers_metric_depth_of_ground_and_wall():
    h, w = 64, 128
    true, _ = _true_pano_depth(h, w)
    rng = np.random.default_rng(0)
    k = 0.0371  # the teacher's unknown scale
    rel = np.where(np.isfinite(true), true, 1e4) * k * (1 + 0.01 * rng.standard_normal((h, w)))
    out = _da2_with_depth(rel.astype(np.float32)).predict(np.zeros((h, w, 3), np.uint8),
                                                          ImageMeta("a.jpg", "grd", "equirect", CAM_H))
    d = out["grd_depth"]
    sel = np.isfinite(true) & (true <= 100.0) & (d["valid"] > 0)
    rel_err = np.abs(d["depth_m"][sel] - true[sel]) / true[sel]
    assert np.median(rel_err) < 0.02
    assert abs(d["scale"][0] * k - 1) < 0.02
    # sky (and anything beyond max depth) is invalid, with zero depth
    assert not d["valid"][~np.isfinite(true)].any() and (d["depth_m"][d["valid"] == 0] == 0).all()
    # the wall is really in the picture: part of the valid rays are not road
    assert (np.abs(d["depth_m"][sel] * -scale.equirect_rays(h, w)[sel][:, 2] - CAM_H) > 0.1).mean() > 0.05


def test_scale_uses_lower_region_then_widens():
    h, w = 40, 80
    true, d = _true_pano_depth(h, w)
    rel = np.where(np.isfinite(true), true, 0.0)
    valid = rel > 0
    res = scale.recover_scale(rel * 3.0, valid, d, CAM_H)
    assert not res.widened and abs(res.scale * 3.0 - 1) < 1e-4
    # keep only rows just below the horizon (above 0.55 H): the rule must widen to them
    rows = (np.arange(h) + 0.5) / h
    few = valid & ((rows > 0.5) & (rows <= 0.55))[:, None]
    res = scale.recover_scale(rel * 3.0, few, d, CAM_H)
    assert res.widened and res.n_used == few.sum() and abs(res.scale * 3.0 - 1) < 1e-4
    assert scale.recover_scale(rel, np.zeros_like(valid), d, CAM_H).scale == 0.0


def test_pinhole_disparity_to_metric_radial_depth():
    h, w = 48, 160
    K = np.array([[80.0, 0, 79.5], [0, 80.0, 23.5], [0, 0, 1]], np.float32)
    d = scale.pinhole_rays(K, h, w)
    with np.errstate(divide="ignore"):
        t_ground = np.where(d[..., 2] < -1e-6, 1.65 / -d[..., 2], np.inf)
    z_depth = t_ground * d[..., 1]  # optical axis = +y_grd
    disparity = np.where(np.isfinite(z_depth), 7.0 / z_depth, 0.0)  # affine-invariant up to scale
    rel = scale.radial_from_disparity(disparity, d)
    out = scale.metric_depth(rel, d, 1.65, 100.0)
    ok = (out["valid"] > 0) & np.isfinite(t_ground)
    assert ok.sum() > 0.3 * h * w
    np.testing.assert_allclose(out["depth_m"][ok], t_ground[ok], rtol=1e-3)
    assert not out["valid"][: h // 2 - 1].any()  # above the horizon: sky, invalid


def _periodic(h: int, w: int) -> np.ndarray:
    u = np.arange(w) * 2 * np.pi / w
    img = np.sin(u)[None, :] + 0.5 * np.cos(2 * u)[None, :] * np.linspace(0, 1, h)[:, None]
    return np.stack([img, -img, img**2], -1).astype(np.float32)  # [H, W, 3]


@pytest.mark.parametrize("n_tiles", [3, 4, 6, 8])
def test_stitch_identity_reproduces_periodic_image(n_tiles):
    img = _periodic(16, 32)
    out = tiling.segment_panorama(img, lambda t: t.transpose(2, 0, 1), n_tiles)
    np.testing.assert_allclose(out, img.transpose(2, 0, 1), atol=1e-5)


def test_stitch_has_no_seam_with_disagreeing_tiles():
    h, w = 16, 32
    calls = iter(range(100))
    out = tiling.segment_panorama(np.zeros((h, w, 3), np.float32),
                                  lambda t: np.full((1, h, h), 3.0 * next(calls)), 6)[0, 0]
    jumps = np.abs(np.diff(out))
    seam = abs(out[0] - out[-1])  # across u = +-1
    assert jumps.max() > 0.1 and seam <= 1.01 * jumps.max()
    # without the wrap, the seam jumps by far more than any interior step
    flat = tiling.segment_panorama(np.zeros((h, w, 3), np.float32),
                                   lambda t: np.full((1, h, h), 3.0 * next(calls)), 6, wrap=False)[0, 0]
    assert abs(flat[0] - flat[-1]) > 2 * np.abs(np.diff(flat)).max()


def test_tile_columns():
    cols = tiling.tile_columns(32, 16, 6)
    assert all(len(c) == 16 for c in cols) and set(np.concatenate(cols)) == set(range(32))
    assert cols[0][0] == 27 and cols[0][-1] == 10  # centre 32 / 12 columns: straddles the seam
    with pytest.raises(ValueError, match="do not overlap"):
        tiling.tile_columns(32, 16, 2)
    flat = tiling.tile_columns(100, 30, 2, wrap=False)
    assert flat[0][0] == 0 and flat[-1][-1] == 99 and len(flat) >= 4


def test_combine_rule_sum_at_most_one():
    per_prompt = np.array([[[0.9]], [[0.2]], [[0.8]], [[0.7]]], np.float32)
    out = combine(per_prompt, [0, 0, 1, 2])
    assert out.shape == (3, 1, 1)
    np.testing.assert_allclose(out[:, 0, 0], np.array([0.9, 0.8, 0.7]) / 2.4, rtol=1e-6)
    low = combine(np.array([[[0.1]], [[0.2]]], np.float32), [0, 2])
    np.testing.assert_allclose(low[:, 0, 0], [0.1, 0.0, 0.2])


def test_prompts_yaml(tmp_path):
    assert set(load_prompts(None)) == set(CLASSES)
    good = tmp_path / "p.yaml"
    good.write_text("paved: [road]\nbuilding: [building, house]\nvegetation: [tree]\n")
    assert load_prompts(str(good))["building"] == ["building", "house"]
    bad = tmp_path / "b.yaml"
    bad.write_text("paved: [road]\nbuildings: [x]\nvegetation: [tree]\n")
    with pytest.raises(ValueError, match="exactly the classes"):
        load_prompts(str(bad))
    bad.write_text("paved: []\nbuilding: [x]\nvegetation: [tree]\n")
    with pytest.raises(ValueError, match="'paved' must be a non-empty list"):
        load_prompts(str(bad))
    with pytest.raises(FileNotFoundError, match="nope.yaml"):
        load_prompts(str(tmp_path / "nope.yaml"))


def test_registry_lists_choices():
    with pytest.raises(ValueError, match="unknown teacher 'midas'; known: da2 .*dav2 .*sam3"):
        build_teacher("midas", TeacherOptions(view="grd", camera="equirect", weights=""))


def test_weights_sha256_cached_by_mtime_and_size(tmp_path, monkeypatch):
    monkeypatch.setenv("GEOSEM_CACHE", str(tmp_path / "cache"))
    folder = tmp_path / "w"
    folder.mkdir()
    (folder / "model.safetensors").write_bytes(b"abc")
    (folder / "config.json").write_text("{}")
    first = weights.weights_sha256(folder)
    assert (tmp_path / "cache" / "weights_sha256.json").is_file()
    calls = []
    real = weights.hashlib.sha256
    monkeypatch.setattr(weights.hashlib, "sha256", lambda *a: calls.append(1) or real(*a))
    assert weights.weights_sha256(folder) == first and len(calls) == 1  # only the folder digest
    (folder / "model.safetensors").write_bytes(b"abcd")
    assert weights.weights_sha256(folder) != first
    with pytest.raises(FileNotFoundError, match="no weight files"):
        weights.weights_sha256(tmp_path / "cache")


def test_walker_layouts_and_errors(tmp_path):
    import cv2

    for rel in ["NewYork/panorama/b,1,2,.jpg", "NewYork/panorama/a,1,2,.jpg", "Seattle/satellite/s_1_2.png"]:
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(tmp_path / rel), np.zeros((4, 8, 3), np.uint8))
    items = walk.list_images("vigor", tmp_path, "grd")
    assert [i.meta.relpath for i in items] == ["NewYork/panorama/a,1,2,.jpg", "NewYork/panorama/b,1,2,.jpg"]
    assert items[0].meta.camera == "equirect" and items[0].meta.cam_height_m == 2.5
    assert walk.shard(list(range(7)), 1, 3) == [1, 4]
    with pytest.raises(FileNotFoundError, match="raw_data"):
        walk.list_images("kitti", tmp_path, "grd")
    with pytest.raises(ValueError, match="unknown dataset 'cvusa'"):
        walk.list_images("cvusa", tmp_path, "grd")
    calib = tmp_path / "calib.txt"
    calib.write_text("P_rect_02: 1 0 2 0 0 3 4 0 0 0 1 0\n")
    np.testing.assert_array_equal(walk.read_kitti_K(calib), [[1, 0, 2], [0, 3, 4], [0, 0, 1]])
    calib.write_text("P_rect_02: 1 0 2\n")
    with pytest.raises(ValueError, match="calib.txt:1: P_rect_02 must be 12 numbers"):
        walk.read_kitti_K(calib)
