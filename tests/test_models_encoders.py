"""Encoders: tiny DINOv2 (random and from a local folder), BF16 feature region, checkpoints."""

from __future__ import annotations

import pytest
import torch
from safetensors.torch import load_file, save_file

from geosem.models.build import build_model
from geosem.models.encoders import build_encoder
from geosem.models.testing import TINY_DINOV2, TINY_SIZES, random_batch, tiny_config

pytestmark = pytest.mark.usefixtures("one_thread")


def test_tiny_dinov2_token_grid_and_radial_blocks():
    enc = build_encoder(tiny_config("dinov2").model.encoder)
    x = torch.rand(2, 3, 70, 140)
    out = enc(x)
    assert out["appearance"].shape == (2, 32, 5, 10)
    assert [f.shape for f in out["radial_feats"]] == [(2, 32, 5, 10)] * 2
    # blocks 11 and 23 are hidden_states[12] and [24], the patch tokens after the CLS token
    norm = (x - enc.mean) / enc.std
    with torch.no_grad():
        hs = enc.vit(pixel_values=norm, output_hidden_states=True).hidden_states
    assert len(hs) == 25
    ref = hs[12][:, 1:].transpose(1, 2).reshape(2, 32, 5, 10)
    torch.testing.assert_close(out["radial_feats"][0], ref)
    torch.testing.assert_close(out["radial_feats"][1], hs[24][:, 1:].transpose(1, 2).reshape(2, 32, 5, 10))
    assert not torch.allclose(out["radial_feats"][0], out["radial_feats"][1])
    assert all(not p.requires_grad for p in enc.parameters()) and not enc.training


def test_dinov2_from_local_folder_and_clear_errors(tmp_path):
    from transformers import Dinov2Config, Dinov2Model

    Dinov2Model(Dinov2Config(**TINY_DINOV2)).save_pretrained(tmp_path / "dino")
    local = {"model.encoder.hf_config": "{}", "model.encoder.path": str(tmp_path / "dino")}
    cfg = tiny_config("dinov2", **local)
    enc = build_encoder(cfg.model.encoder)
    assert enc(torch.rand(1, 3, 70, 140))["appearance"].shape == (1, 32, 5, 10)
    assert enc.reference() == {"name": "dinov2", "path": str(tmp_path / "dino")}
    with pytest.raises(ValueError, match="model.encoder.path is empty"):
        build_encoder(tiny_config("dinov2", **{"model.encoder.hf_config": "{}"}).model.encoder)
    with pytest.raises(FileNotFoundError, match="no config.json"):
        local["model.encoder.path"] = str(tmp_path / "missing")
        build_encoder(tiny_config("dinov2", **local).model.encoder)


def test_inputs_are_fitted_to_the_stride():
    enc = build_encoder(tiny_config("cnn_small").model.encoder)
    assert enc(torch.rand(1, 3, 30, 61))["appearance"].shape == (1, 16, 4, 8)
    with pytest.raises(ValueError, match=r"\[B, 3, H, W\]"):
        enc(torch.rand(1, 4, 32, 64))


def test_seeded_cnn_init_is_deterministic():
    a = build_encoder(tiny_config("cnn_small").model.encoder)
    torch.manual_seed(123)  # the global RNG must not matter
    b = build_encoder(tiny_config("cnn_small").model.encoder)
    c = build_encoder(tiny_config("cnn_small", **{"model.encoder.init_seed": 1}).model.encoder)
    assert torch.equal(a.blocks[0][0].weight, b.blocks[0][0].weight)
    assert not torch.equal(a.blocks[0][0].weight, c.blocks[0][0].weight)


def test_encoder_runs_in_bf16_and_everything_after_in_fp32():
    torch.manual_seed(0)
    model = build_model(tiny_config("cnn_small", "radial"))
    seen = {}
    model.encoder.register_forward_hook(lambda m, i, o: seen.update(enc=o["appearance"].dtype))
    model.ground.inp.register_forward_pre_hook(
        lambda m, i: seen.update(after=(i[0].dtype, torch.is_autocast_enabled("cpu")))
    )
    batch = random_batch(1, *TINY_SIZES["cnn_small"])
    with torch.autocast("cpu", dtype=torch.bfloat16):  # as accelerate wraps forward
        pred = model(batch)
    assert seen["enc"] == torch.bfloat16
    assert seen["after"] == (torch.float32, False)
    assert all(v.dtype == torch.float32 for v in pred.values() if v.is_floating_point())
    no = "'no'"  # quoted: YAML reads a bare no as False
    fp32 = build_model(tiny_config("cnn_small", "radial", **{"train.mixed_precision": no}))
    fp32.encoder.register_forward_hook(lambda m, i, o: seen.update(enc32=o["appearance"].dtype))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        fp32(batch)
    assert seen["enc32"] == torch.float32


@pytest.mark.parametrize("trainable", [False, True])
def test_trainable_state_dict_round_trip(tmp_path, trainable):
    extra = {"model.encoder.trainable": trainable}
    torch.manual_seed(0)
    a = build_model(tiny_config("cnn_small", "radial", **extra)).eval()
    state = a.trainable_state_dict()
    assert any(k.startswith("encoder.") for k in state) == trainable
    assert "ground.pos" in state and "dustbin" in state
    save_file(state, str(tmp_path / "m.safetensors"))
    torch.manual_seed(1)
    b = build_model(tiny_config("cnn_small", "radial", **extra)).eval()
    batch = random_batch(2, *TINY_SIZES["cnn_small"])
    assert not torch.allclose(a(batch)["desc_grd"], b(batch)["desc_grd"])
    b.load_trainable_state_dict(load_file(str(tmp_path / "m.safetensors")))
    pa, pb = a(batch), b(batch)
    for k in pa:
        torch.testing.assert_close(pa[k], pb[k], rtol=0, atol=0)
    with pytest.raises(ValueError, match="missing"):
        b.load_trainable_state_dict({k: v for k, v in state.items() if k != "dustbin"})
