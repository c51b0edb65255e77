"""Bad target content and out-of-tile labels are clear DataErrors naming the file (issue 27,
items 4 and 5), reported by ``check-data --targets``, skipped and counted under
``data.skip_bad_samples``; a bit-flipped resized-cache file is rebuilt; a run whose every step
was skipped ends non-zero. On a private copy of the tiny synthetic VIGOR set."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import torch
from fault_helpers import copy_tiny_vigor

from geosem.data import targets as T
from geosem.data.io import DataError

ALL = {"grd_depth", "grd_sem", "sat_height", "sat_sem"}


@pytest.fixture()
def vroot(tmp_path):
    return copy_tiny_vigor(tmp_path / "data")


def _ds(root, split="test", resized="off", **kw):
    from omegaconf import OmegaConf

    from geosem.data.build import build_dataset
    from geosem.data.config import DataConfig

    cfg = OmegaConf.merge(OmegaConf.structured(DataConfig), dict(
        dataset="vigor", root=str(root), grd_size=[32, 64], sat_size=[32, 32], resized_cache=resized, **kw))
    return build_dataset(cfg, split, need_targets=ALL)


def _rewrite(root, kind, rel, fn) -> None:
    data = T.read_target(root / "targets", kind, rel)
    prov = T.read_target_provenance(root / "targets", kind, rel)
    path = T.target_path(root / "targets", kind, rel)
    from safetensors.numpy import save_file

    meta = {"kind": kind, "provenance": T._read_meta(path)["provenance"], "config_hash": prov.config_hash()}
    save_file({k: np.ascontiguousarray(v) for k, v in fn(data).items()}, str(path), metadata=meta)


def _nan_depth(d):
    d["depth_m"][0, :4] = np.nan
    return d


def _probs_above_one(d):
    d["probs"] = (d["probs"].astype(np.float32) * 1.5).astype(np.float16)
    return d


def _truncate(root, kind, rel):
    p = T.target_path(root / "targets", kind, rel)
    p.write_bytes(p.read_bytes()[:40])


CASES = {
    "truncated": (lambda r, rel: _truncate(r, "grd_depth", rel),
                  "unreadable target file, truncated or damaged"),
    "NaN depth": (lambda r, rel: _rewrite(r, "grd_depth", rel, _nan_depth), r"'depth_m' has 4 non-finite"),
    "probabilities above 1": (lambda r, rel: _rewrite(r, "grd_sem", rel, _probs_above_one),
                              r"'probs' has values in \[.*expected \[0, 1\]"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_target_content_is_a_data_error_naming_the_file(vroot, case):
    damage, message = CASES[case]
    ds = _ds(vroot)
    rel = ds.describe(0).grd_rel
    damage(vroot, rel)
    with pytest.raises(DataError, match=message) as e:
        ds[0]
    assert str(vroot / "targets") in str(e.value) and rel.rsplit(".", 1)[0] in str(e.value)


def test_check_data_targets_reads_every_file_and_reports_them(vroot, capsys):
    from geosem.cli import main

    ds = _ds(vroot)
    for i, (damage, _) in enumerate(v for _, v in sorted(CASES.items())):
        damage(vroot, ds.describe(i).grd_rel)
    args = ["check-data", "--dataset", "vigor", "--root", str(vroot), "--split", "test", "--workers", "1"]
    assert main(args) == 0  # without --targets only their presence is counted
    capsys.readouterr()
    assert main(args + ["--targets"]) == 1
    out = capsys.readouterr().out
    assert "ERROR bad target files: 3" in out
    assert "unreadable target file" in out and "non-finite" in out and "expected [0, 1]" in out


def test_skip_bad_samples_skips_bad_targets_and_counts_them(vroot, caplog):
    ds = _ds(vroot, skip_bad_samples=True)
    _rewrite(vroot, "grd_depth", ds.describe(0).grd_rel, _nan_depth)
    with caplog.at_level(logging.WARNING):
        got = ds[0]
    assert got["sample_id"] == ds.describe(1).sample_id and list(ds.bad_samples) == [0]
    assert "skipping bad sample 0" in caplog.text and "non-finite" in caplog.text


def test_a_bit_flipped_resized_cache_file_is_rebuilt(vroot, caplog):
    from geosem.data.resized import cache_path

    ds = _ds(vroot, resized="all")
    first = ds[0]
    m = ds.describe(0)
    path = cache_path(ds.resized.cache_dir, "grd", ds.grd_hw, m.grd_rel)
    data = bytearray(path.read_bytes())
    data[-5] ^= 0xFF  # inside the last array: the file still opens
    path.write_bytes(bytes(data))
    with caplog.at_level(logging.WARNING):
        again = _ds(vroot, resized="all")[0]
    assert "does not match its checksum; rebuilding it" in caplog.text
    for k, v in first.items():
        if torch.is_tensor(v):
            assert torch.equal(v, again[k]), k
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        _ds(vroot, resized="all")[0]
    assert "does not match" not in caplog.text  # rewritten with its checksum


# ---- labels outside the tile (item 5) ---------------------------------------------------------
def _offset_outside(vroot) -> str:
    labels = vroot / "splits__corrected" / "SynthA" / "same_area_balanced_test__corrected.txt"
    lines = labels.read_text().splitlines()
    fields = lines[0].split()
    fields[2] = "9000.0"  # row offset of the positive tile, far outside it
    lines[0] = " ".join(fields)
    labels.write_text("\n".join(lines) + "\n")
    return fields[0]


def test_the_loader_refuses_a_label_outside_the_tile_as_check_data_does(vroot, capsys):
    from geosem.cli import main

    pano = _offset_outside(vroot)
    ds = _ds(vroot)
    i = next(j for j in range(len(ds)) if pano in ds.describe(j).grd_rel)
    with pytest.raises(DataError, match="outside the .* tile .*check-data reports it"):
        ds[i]
    skipping = _ds(vroot, skip_bad_samples=True)
    assert skipping[i]["sample_id"] != ds.describe(i).sample_id and i in skipping.bad_samples
    assert main(["check-data", "--dataset", "vigor", "--root", str(vroot), "--split", "test"]) == 1
    assert "offsets outside the tile" in capsys.readouterr().out


def test_a_run_whose_every_step_is_skipped_ends_non_zero(tmp_path):
    from _train_toy import make_trainer

    from geosem.train.fit import fit
    from geosem.train.loop import BadStepLimit
    from geosem.train.toy import ToyModel

    class NaNModel(ToyModel):
        def loss(self, pred, batch):
            out = super().loss(pred, batch)
            return {k: v * float("nan") for k, v in out.items()}

    tr = make_trainer(tmp_path, "train.max_steps=3", "train.max_bad_steps=10", "train.val_every=-1",
                      "train.global_batch=8", model=NaNModel())
    with pytest.raises(BadStepLimit, match="every one of the 3 steps of this run was skipped"):
        fit(tr)
