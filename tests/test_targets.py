"""Pseudo-target cache: round trip, atomic writes, provenance checks, clear errors."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from geosem.data import targets as T

REL = "NewYork/panorama/abc,40.7,-74.0,.jpg"


def _prov(**kw) -> T.Provenance:
    base = dict(producer="synthetic-exact", producer_version="1", input_size=[8, 16])
    base.update(kw)
    return T.Provenance(**base)


def _depth(h=8, w=16, fill=1.0) -> dict[str, np.ndarray]:
    return {
        "depth_m": np.full((h, w), fill, np.float32),
        "valid": np.ones((h, w), np.uint8),
        "scale": np.ones(1, np.float32),
    }


def test_path_layout(tmp_path):
    p = T.target_path(tmp_path, "grd_depth", REL)
    assert p == tmp_path / "grd_depth" / "NewYork/panorama/abc,40.7,-74.0,.safetensors"
    with pytest.raises(ValueError, match="unknown target kind"):
        T.target_path(tmp_path, "depth", REL)
    with pytest.raises(ValueError, match="relative"):
        T.target_path(tmp_path, "grd_sem", "../x.png")


def test_config_hash_stable_and_sensitive():
    a, b = _prov(extra={"b": 1, "a": 2}), _prov(extra={"a": 2, "b": 1})
    assert a.config_hash() == b.config_hash() and len(a.config_hash()) == 16
    assert a.config_hash() != _prov(input_size=[8, 17]).config_hash()
    assert a.config_hash() != _prov(prompts={"paved": "road"}).config_hash()


def test_round_trip_every_kind(tmp_path):
    rng = np.random.default_rng(0)
    data = {
        "grd_depth": _depth(),
        "sat_height": {"height": rng.random((6, 6), dtype=np.float32),
                       "raw_percentiles": np.arange(5, dtype=np.float32)},
        "grd_sem": {"probs": rng.random((3, 8, 16)).astype(np.float16)},
        "sat_sem": {"probs": rng.random((3, 6, 6)).astype(np.float16)},
    }
    prov = _prov()
    for kind, tensors in data.items():
        T.write_target(tmp_path, kind, REL, tensors, prov)
        T.write_manifest(tmp_path, kind, prov)
        got = T.read_target(tmp_path, kind, REL)
        for name, arr in tensors.items():
            assert got[name].dtype == arr.dtype
            np.testing.assert_array_equal(got[name], arr)
        assert T.has_target(tmp_path, kind, REL, prov.config_hash())
        assert T.read_manifest(tmp_path, kind)["n_files"] == 1
    assert T.read_target_provenance(tmp_path, "grd_sem", REL) == prov


def test_wrong_tensors_refused(tmp_path):
    bad = _depth()
    bad["depth_m"] = bad["depth_m"].astype(np.float64)
    with pytest.raises(ValueError, match="depth_m.*float32"):
        T.write_target(tmp_path, "grd_depth", REL, bad, _prov())
    with pytest.raises(ValueError, match="needs tensors"):
        T.write_target(tmp_path, "grd_sem", REL, {"p": np.zeros((3, 2, 2), np.float16)}, _prov())


def test_killed_write_leaves_old_file(tmp_path, monkeypatch):
    prov = _prov()
    path = T.write_target(tmp_path, "grd_depth", REL, _depth(fill=1.0), prov)
    # a stray temporary file of a killed writer is ignored by readers and the manifest count
    stray = path.parent / ("." + path.name + ".dead.tmp")
    stray.write_bytes(b"half-written garbage")

    import safetensors.numpy as stn

    def dying_save(arrays, filename, metadata=None):
        with open(filename, "wb") as f:
            f.write(b"partial")
        raise KeyboardInterrupt

    monkeypatch.setattr(stn, "save_file", dying_save)
    with pytest.raises(KeyboardInterrupt):
        T.write_target(tmp_path, "grd_depth", REL, _depth(fill=7.0), prov)
    monkeypatch.undo()
    got = T.read_target(tmp_path, "grd_depth", REL, expect_hash=prov.config_hash())
    assert float(got["depth_m"][0, 0]) == 1.0
    leftovers = {p.name for p in path.parent.iterdir()}
    assert leftovers == {path.name, stray.name}  # the dying write cleaned its own temp file
    assert T.count_targets(tmp_path, "grd_depth") == 1


def test_foreign_provenance_refused(tmp_path):
    mine, other = _prov(), _prov(producer="da2-spherevit", weights_sha256="ff")
    T.write_target(tmp_path, "grd_depth", REL, _depth(), other)
    T.write_manifest(tmp_path, "grd_depth", mine)
    with pytest.raises(ValueError) as e:
        T.read_target(tmp_path, "grd_depth", REL)
    assert "producer: 'da2-spherevit' != 'synthetic-exact'" in str(e.value)
    assert "weights_sha256" in str(e.value) and "allow_foreign_targets" in str(e.value)
    with pytest.raises(ValueError, match="foreign target"):
        T.read_target(tmp_path, "grd_depth", REL, expect_hash=mine)
    assert T.read_target(tmp_path, "grd_depth", REL, allow_foreign=True)["depth_m"].shape == (8, 16)
    assert not T.has_target(tmp_path, "grd_depth", REL, mine.config_hash())
    assert T.has_target(tmp_path, "grd_depth", REL, other)


def test_missing_target_message(tmp_path):
    T.write_manifest(tmp_path, "sat_sem", _prov(), n_files=0)
    with pytest.raises(FileNotFoundError) as e:
        T.read_target(tmp_path, "sat_sem", "Seattle/satellite/satellite_1_2.png")
    msg = str(e.value)
    assert os.fspath(tmp_path / "sat_sem" / "Seattle/satellite/satellite_1_2.safetensors") in msg
    assert "geosem synth" in msg
    with pytest.raises(FileNotFoundError, match="geosem targets --kind grd_sem"):
        T.read_target(tmp_path, "grd_sem", REL)
    assert not T.has_target(tmp_path, "grd_sem", REL, "0" * 16)


def test_manifest_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="manifest"):
        T.read_manifest(tmp_path, "grd_sem")
    assert T.read_manifest(tmp_path, "grd_sem", missing_ok=True) is None
    p = tmp_path / "grd_sem" / "manifest.json"
    p.parent.mkdir()
    p.write_text(json.dumps({"kind": "grd_sem"}))
    with pytest.raises(ValueError, match="missing key 'provenance'"):
        T.read_manifest(tmp_path, "grd_sem")
