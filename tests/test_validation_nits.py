"""Each validation nit of issue 27 (item 9) is a clear error before anything is written."""

from __future__ import annotations

import shutil

import pytest
from fault_helpers import ROOT, TOY, copy_tiny_vigor

from geosem.cli import main
from geosem.data.io import DataError

TINY = str(ROOT / "configs" / "tiny.yaml")


@pytest.mark.parametrize("override, message", [
    ("data.grd_size=[32]", "data.grd_size=[32]: expected [H, W], two positive integers"),
    ("data.grd_size=[0,0]", "data.grd_size=[0, 0]: expected [H, W], two positive integers"),
    ("data.sat_size=[64,-1]", "data.sat_size=[64, -1]: expected [H, W]"),
    ("train.max_steps=-3", "train.max_steps=-3: expected a number >= 0 (0: train by train.epochs)"),
    ("run.dist_timeout_s=-1", "run.dist_timeout_s=-1"),
])
def test_bad_values_are_refused_before_the_run_dir_exists(tmp_path, capsys, override, message):
    run = tmp_path / "run"
    assert main(["train", "--config", TINY, "--run-dir", str(run), override]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not run.exists()


def test_a_non_utf8_label_file_is_a_data_error_naming_it(tmp_path):
    from omegaconf import OmegaConf

    from geosem.data.build import build_dataset
    from geosem.data.config import DataConfig

    root = copy_tiny_vigor(tmp_path / "data")
    labels = root / "splits__corrected" / "SynthA" / "same_area_balanced_train__corrected.txt"
    labels.write_bytes(labels.read_bytes() + b"caf\xe9 \xff\n")
    cfg = OmegaConf.merge(OmegaConf.structured(DataConfig), {"dataset": "vigor", "root": str(root)})
    with pytest.raises(DataError, match=rf"{labels}:\d+: label file is not UTF-8 text \(byte 0xe9"):
        build_dataset(cfg, "train")


def test_an_option_after_a_key_value_argument_is_accepted(capsys):
    assert main(["train", "--config", TINY, "train.max_steps=1", "--print-config", "train.lr=0.5"]) == 0
    out = capsys.readouterr().out
    assert "max_steps: 1" in out and "lr: 0.5" in out
    with pytest.raises(SystemExit):  # an unknown option is still refused
        main(["train", "--config", TINY, "train.max_steps=1", "--print-config", "--nope"])


def test_an_incompatible_weights_resume_writes_nothing(tmp_path, capsys):
    import torch
    from safetensors.torch import load_file, save_file

    from geosem.train.checkpoint import write_checksums

    run = tmp_path / "run"
    args = ["train", "--config", TINY, "--run-dir", str(run), *TOY, "train.global_batch=40",
            "train.max_steps=2", "train.val_every=-1", "train.ckpt_every=1"]
    assert main(args) == 0
    ck = run / "checkpoints" / "step_00000002"
    weights = load_file(str(ck / "model.safetensors"))
    weights = {k: torch.zeros(v.shape[0] + 1, *v.shape[1:]) for k, v in weights.items()}  # other shapes
    save_file(weights, str(ck / "model.safetensors"))
    write_checksums(ck)  # sealed: not damage, weights of another model
    before = {p.relative_to(run): p.read_bytes() for p in run.rglob("*") if p.is_file() and p.name != ".lock"}
    shutil.rmtree(run / "checkpoints" / "step_00000001")  # --resume auto could fall back to it
    before = {k: v for k, v in before.items() if "step_00000001" not in str(k)}
    assert main(["train", "--config", TINY, "--run-dir", str(run), "--resume", str(ck), *args[5:]]) == 2
    err = capsys.readouterr().err
    assert "weights have another shape than the model's" in err
    after = {p.relative_to(run): p.read_bytes() for p in run.rglob("*") if p.is_file() and p.name != ".lock"}
    assert after == before  # config.yaml, train.log, env.json, tb/ untouched
