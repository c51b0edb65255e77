"""`geosem pretrain-encoder` (geosem/models/pretrain.py): training cities only, resumable, cached."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from geosem.config import load_config
from geosem.data.synth import generate
from geosem.models import pretrain as pt


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synth")
    generate("tiny", out, seed=0, datasets="vigor", progress=False)
    return out / "VIGOR"


def _cfg(root: Path):
    return load_config("tiny", [f"data.root={root}", "data.area=cross", "data.train_cities=[SynthA]",
                                "data.test_cities=[SynthB]", "data.grd_size=[32,64]", "data.sat_size=[32,32]",
                                "model.encoder.name=cnn_circ", "model.encoder.channels=16"])


def test_pretraining_sees_training_cities_only(root):
    imgs = pt.training_images(_cfg(root))
    assert imgs["grd"] and imgs["sat"]
    assert all(r.startswith("SynthA/") for r in imgs["grd"] + imgs["sat"])
    test_city = sorted(p.relative_to(root).as_posix() for p in (root / "SynthB").rglob("*.*"))
    assert test_city and not set(test_city) & set(imgs["grd"] + imgs["sat"])


def test_pretraining_is_resumable_cached_and_redone_when_inputs_change(root, tmp_path, monkeypatch,
                                                                       one_thread):
    cfg = _cfg(root)
    ref = pt.pretrain(cfg, tmp_path / "ref", steps=4, batch=2, ckpt_every=2, log=lambda m: None)
    want = load_file(str(ref))
    calls = {"n": 0}
    real = pt.step_loss

    def failing(*a, **k):
        calls["n"] += 1
        if calls["n"] == 3:
            raise RuntimeError("killed")
        return real(*a, **k)

    monkeypatch.setattr(pt, "step_loss", failing)
    with pytest.raises(RuntimeError, match="killed"):
        pt.pretrain(cfg, tmp_path / "cut", steps=4, batch=2, ckpt_every=2, log=lambda m: None)
    assert (tmp_path / "cut" / "state.pt").is_file()
    assert not (tmp_path / "cut" / "encoder.safetensors").exists()
    monkeypatch.setattr(pt, "step_loss", real)
    logs: list[str] = []
    got = load_file(str(pt.pretrain(cfg, tmp_path / "cut", steps=4, batch=2, ckpt_every=2, log=logs.append)))
    assert any("resuming at step 2" in m for m in logs)
    for k in want:
        assert torch.equal(got[k], want[k]), k
    logs.clear()
    pt.pretrain(cfg, tmp_path / "cut", steps=4, batch=2, ckpt_every=2, log=logs.append)
    assert any("up to date" in m for m in logs)
    logs.clear()
    pt.pretrain(cfg, tmp_path / "cut", steps=4, batch=2, seed=1, ckpt_every=2, log=logs.append)
    assert any("other settings" in m for m in logs)
    redone = load_file(str(tmp_path / "cut" / "encoder.safetensors"))
    assert not torch.equal(redone["proj.weight"], want["proj.weight"])


def test_the_pretrained_encoder_loads_and_is_recorded(root, tmp_path, one_thread):
    from omegaconf import OmegaConf

    from geosem.models.config import EncoderConfig
    from geosem.models.encoders import build_encoder

    out = tmp_path / "enc"
    pt.pretrain(_cfg(root), out, steps=2, batch=2, log=lambda m: None)
    enc = build_encoder(OmegaConf.structured(EncoderConfig(name="cnn_circ", channels=16, path=str(out))))
    saved = load_file(str(out / "encoder.safetensors"))
    assert torch.equal(enc.state_dict()["proj.weight"], saved["proj.weight"])
    assert len(enc.reference()["weights_sha256"]) == 64
    with pytest.raises(FileNotFoundError, match="pretrain-encoder"):
        build_encoder(OmegaConf.structured(EncoderConfig(name="cnn_circ", channels=16,
                                                         path=str(tmp_path / "none"))))
    with pytest.raises(ValueError, match="does not fit"):
        build_encoder(OmegaConf.structured(EncoderConfig(name="cnn_circ", channels=8, path=str(out))))
