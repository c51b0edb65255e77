"""The resized-sample cache (``data.resized_cache``): samples bit-identical to the uncached
loader, and never served from a stale file (synthetic ``tiny`` set, all four targets)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch
from data_fixtures import data_cfg

from geosem.data import resized
from geosem.data import targets as T
from geosem.data.build import build_dataset
from geosem.data.sample import collate, rolled

ALL = {"grd_depth", "grd_sem", "sat_height", "sat_sem"}
SIZES = {"down": ([32, 64], [32, 32]), "up": ([96, 192], [96, 96])}  # tiny: 64x128 panoramas, 64-px tiles


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    from geosem.data.synth.generate import generate

    out = tmp_path_factory.mktemp("synth")
    generate("tiny", out, seed=0, progress=False)
    return out


@pytest.fixture()
def vroot(synth, tmp_path):
    """A private copy of the tiny VIGOR set (the tests below rewrite its files)."""
    return shutil.copytree(synth / "VIGOR", tmp_path / "VIGOR")


def _ds(root, mode, split="test", size="down", dataset="vigor", **kw):
    grd, sat = SIZES[size]
    cfg = data_cfg(dataset=dataset, root=str(root), grd_size=grd, sat_size=sat, resized_cache=mode, **kw)
    return build_dataset(cfg, split, need_targets=ALL)


def _same(a: dict, b: dict) -> None:
    """The same batch (the contract: an item's soft-class maps may be float16, collate makes them
    float32) and the same item values."""
    for k, v in a.items():
        if torch.is_tensor(v):
            assert torch.equal(v.float(), b[k].float()), k
    a, b = collate([a]), collate([b])
    assert a.keys() == b.keys()
    for k, v in a.items():
        if torch.is_tensor(v):
            assert v.dtype == b[k].dtype and v.shape == b[k].shape, k
            assert torch.equal(v, b[k]), k
        else:
            assert v == b[k], k


def _load(ds, i, seed=0):
    torch.manual_seed(seed)  # the training split draws its roll / noise from torch's RNG
    return ds[i]


@pytest.mark.parametrize("k", [0, 1, 37, 127, 128, -5, 389])
def test_rolled_is_np_roll_in_one_copy(k):
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (4, 128, 3), dtype=np.uint8)
    sem = rng.random((3, 4, 128), dtype=np.float32).astype(np.float16)
    want_img = torch.from_numpy(np.roll(img, -k, axis=1)).permute(2, 0, 1).float()
    assert torch.equal(rolled(img, k, torch.float32, hwc=True), want_img)
    got = rolled(img, k, torch.uint8, hwc=True)  # the uint8 path: cv2.split, then the roll
    assert got.dtype == torch.uint8 and got.is_contiguous() and torch.equal(got.float(), want_img)
    want_sem = torch.from_numpy(np.roll(sem, -k, axis=-1).astype(np.float32))
    assert torch.equal(rolled(sem, k, torch.float32), want_sem)


@pytest.mark.parametrize("mode", ["targets", "all"])
@pytest.mark.parametrize("size", ["down", "up"])
@pytest.mark.parametrize("split", ["test", "train"])
def test_vigor_cached_samples_are_bit_identical(synth, tmp_path, mode, size, split):
    ref = _ds(synth / "VIGOR", "off", split, size, orientation="unknown")
    ds = _ds(synth / "VIGOR", mode, split, size, orientation="unknown", resized_dir=str(tmp_path / "rc"))
    for i in range(len(ref)):
        want = _load(ref, i, seed=i)
        _same(_load(ds, i, seed=i), want)  # a miss: built from the sources and written
        _same(_load(ds, i, seed=i), want)  # a hit: read from the cache
    assert any((tmp_path / "rc").rglob("*.safetensors"))


@pytest.mark.parametrize("tile", ["north_up", "heading_up"])
def test_kitti_cached_samples_are_bit_identical(synth, tmp_path, tile):
    kw = dict(dataset="kitti", kitti_tile=tile, resized_dir=str(tmp_path / "rc"))
    ref = _ds(synth / "KITTI", "off", "train", **{**kw, "resized_dir": ""})
    ds = _ds(synth / "KITTI", "all", "train", **kw)
    for i in range(len(ref)):
        want = _load(ref, i, seed=i)
        assert "prior_yaw_deg" in want
        _same(_load(ds, i, seed=i), want)
        _same(_load(ds, i, seed=i), want)


def _rewrite_target(vroot, kind, rel, fn):
    data = T.read_target(vroot / "targets", kind, rel)
    prov = T.read_target_provenance(vroot / "targets", kind, rel)
    T.write_target(vroot / "targets", kind, rel, fn(data), prov)


def test_changed_target_is_rebuilt(vroot):
    ds = _ds(vroot, "all")
    first = ds[0]
    rel = ds.describe(0).grd_rel
    _rewrite_target(vroot, "grd_sem", rel, lambda d: {"probs": d["probs"][::-1].copy()})
    now = ds[0]
    _same(now, _ds(vroot, "off")[0])
    assert not torch.equal(now["tgt_grd_sem"], first["tgt_grd_sem"])


def test_changed_image_is_rebuilt(vroot):
    import cv2

    ds = _ds(vroot, "all")
    first = ds[0]
    path = vroot / ds.describe(0).sat_rel
    img = cv2.imread(str(path))
    cv2.imwrite(str(path), 255 - img)
    now = ds[0]
    _same(now, _ds(vroot, "off")[0])
    assert not torch.equal(now["sat"], first["sat"])


def test_foreign_manifest_refuses_cached_targets(vroot):
    ds = _ds(vroot, "all")
    ds[0]
    man = vroot / "targets" / "sat_height" / T.MANIFEST
    data = json.loads(man.read_text())
    data["provenance"]["producer_version"] += "-other"
    data["config_hash"] = T.Provenance.from_dict(data["provenance"]).config_hash()
    man.write_text(json.dumps(data))
    with pytest.raises(ValueError, match="foreign target"):
        _ds(vroot, "all")[0]  # a new run reads the new manifest: the cached file is stale
    assert "tgt_sat_height" in _ds(vroot, "all", allow_foreign_targets=True)[0]


def test_truncated_cache_file_is_rebuilt(vroot):
    ds = _ds(vroot, "all")
    want = ds[0]
    m = ds.describe(0)
    path = resized.cache_path(ds.resized.cache_dir, "grd", ds.grd_hw, m.grd_rel)
    path.write_bytes(path.read_bytes()[:100])
    _same(ds[0], want)
    assert path.stat().st_size > 100


def test_unwritable_cache_folder_loads_without_it(vroot, tmp_path, caplog):
    blocker = tmp_path / "not_a_folder"
    blocker.write_text("x")
    ds = _ds(vroot, "all", resized_dir=str(blocker / "rc"))
    _same(ds[0], _ds(vroot, "off")[0])
    assert "not writable" in caplog.text


def test_unknown_mode_lists_the_modes(synth):
    with pytest.raises(ValueError, match="off, targets, all"):
        _ds(synth / "VIGOR", "images")


def test_config_choices_are_the_cache_modes():
    from geosem.data.config import DataConfig

    assert DataConfig.CHOICES["resized_cache"] == resized.MODES


def _fletcher_reference(arr: np.ndarray) -> tuple[int, int]:
    """``sum w_i`` and ``sum (i + 1) w_i`` mod 2^64 over the little-endian 64-bit words, in
    Python integers (the definition ``array_checksum`` computes with numpy reductions)."""
    raw = np.ascontiguousarray(arr).tobytes()
    raw += bytes(-len(raw) % 8)
    words = [int.from_bytes(raw[i : i + 8], "little") for i in range(0, len(raw), 8)]
    return sum(words) % 2**64, sum((i + 1) * w for i, w in enumerate(words)) % 2**64


def test_array_checksum_is_the_two_fletcher_sums():
    rng = np.random.default_rng(0)
    for arr in (rng.integers(0, 256, 4096 * 3 + 37, dtype=np.uint8),  # three full rows and a tail
                rng.random((3, 40, 52)).astype(np.float16), rng.random((7, 5), dtype=np.float32),
                np.full(4096, 255, np.uint8), np.zeros(0, np.float32)):
        s1, s2 = _fletcher_reference(arr)
        got = resized.array_checksum(arr)
        assert got[8:] == f"{s1:016x}{s2:016x}", arr.shape
    a = rng.random((4, 6), dtype=np.float32)  # the same bytes as another dtype or shape
    sums = {resized.array_checksum(v) for v in (a, a.reshape(6, 4), a.view(np.int32), a.view(np.uint8))}
    assert len(sums) == 4


def test_array_checksum_catches_every_flipped_byte_and_short_burst():
    """Every bit flip and every other value of every byte (a full 4 KiB row and a tail), every
    change confined to 8 consecutive bytes, and swapped words and rows change the checksum."""
    rng = np.random.default_rng(1)
    base = rng.integers(0, 256, 2 * 4096 + 29, dtype=np.uint8)
    ref = resized.array_checksum(base)
    for i in [*range(4096), *range(2 * 4096 - 8, base.size)]:  # a full row, a row boundary, the tail
        for delta in (1, 2, 4, 8, 16, 32, 64, 128, 255):
            bad = base.copy()
            bad[i] ^= delta
            assert resized.array_checksum(bad) != ref, (i, delta)
    for _ in range(2000):
        i, n = int(rng.integers(0, base.size - 8)), int(rng.integers(2, 9))
        bad = base.copy()
        bad[i : i + n] = rng.integers(0, 256, n, dtype=np.uint8)
        if not np.array_equal(bad, base):
            assert resized.array_checksum(bad) != ref, (i, n)
    words = base[: 2 * 4096].view("<u8").copy()
    for j, k in ((0, 1), (10, 11), (3, 515), (0, 1023)):  # adjacent words, the same column of two rows
        sw = words.copy()
        sw[[j, k]] = sw[[k, j]]
        assert resized.array_checksum(np.concatenate([sw.view(np.uint8), base[2 * 4096 :]])) != ref
    rows = np.concatenate([base[4096 : 2 * 4096], base[:4096], base[2 * 4096 :]])
    assert resized.array_checksum(rows) != ref
