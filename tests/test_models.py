"""GS-FG^2 model: every encoder x height mode trains, frozen parts stay frozen, contract keys."""

from __future__ import annotations

import pytest
import torch

from geosem.models.build import build_model, register_all
from geosem.models.registry import BACKENDS, ENCODERS, HEIGHT_MODES
from geosem.models.testing import TINY_SIZES, random_batch, tiny_config

ENCODER_NAMES = ["cnn_circ", "cnn_small", "dinov2", "oracle_sem", "pointwise"]
MODES = ["radial", "uniform", "learned_softmax"]
CONTRACT = ["desc_grd", "desc_sat", "valid_grd", "valid_sat", "sem_logits_grd", "sem_logits_sat",
            "weights", "dustbin"]
RADIAL = ["surface_logit", "radial_logits", "depth_mean", "depth_std", "likelihood"]


pytestmark = pytest.mark.usefixtures("one_thread")


def _model(encoder="cnn_small", mode="radial", seed=0, **extra):
    torch.manual_seed(seed)
    return build_model(tiny_config(encoder, mode, **extra))


def _batch(encoder="cnn_small", b=2, camera="equirect"):
    grd_hw, sat_hw = TINY_SIZES[encoder]
    return random_batch(b, grd_hw, sat_hw, camera)


def _dummy_loss(pred):
    """A fixed random linear functional of every floating output (reaches every head)."""
    gen = torch.Generator().manual_seed(1)
    total = 0.0
    for v in pred.values():
        if v.is_floating_point():
            total = total + (v * torch.randn(v.shape, generator=gen)).sum()
    return total


def test_registries_cover_the_variants():
    register_all()
    assert ENCODERS.names() == sorted(ENCODER_NAMES)
    others = ["radial_normalised", "learned_radial_gate", "radial_vertical"]  # non-paper; GS-ViewBridge
    assert HEIGHT_MODES.names() == sorted(MODES + others)
    assert "viewbridge" in BACKENDS  # GS-ViewBridge (radial_vertical): tests/test_models_viewbridge.py
    assert "fg2" in BACKENDS


# oracle_sem reads targets, not images: tests/test_feature_cache.py
@pytest.mark.parametrize("encoder", [e for e in ENCODER_NAMES if e != "oracle_sem"])
@pytest.mark.parametrize("mode", MODES)
def test_forward_backward(encoder, mode):
    model = _model(encoder, mode).train()
    pred = model(_batch(encoder))
    n = 9
    for key in CONTRACT + (RADIAL if mode == "radial" else []):
        assert key in pred, key
    if mode != "radial":
        assert not set(RADIAL) & set(pred)
    assert pred["desc_grd"].shape == (2, 16, n, n) and pred["desc_sat"].shape == (2, 16, n, n)
    assert pred["sem_logits_grd"].shape == (2, 3, n, n) and pred["weights"].shape == (2, n, n, 3)
    assert pred["valid_sat"].dtype == torch.bool and pred["valid_sat"].all()
    torch.testing.assert_close(pred["desc_grd"].norm(dim=1), torch.ones(2, n, n))
    torch.testing.assert_close(pred["desc_sat"].norm(dim=1), torch.ones(2, n, n))
    for k, v in pred.items():
        assert torch.isfinite(v.float()).all(), k
        if v.is_floating_point():
            assert v.dtype == torch.float32, k
    _dummy_loss(pred).backward()
    assert not model.encoder.training
    for name, p in model.named_parameters():
        if name.startswith("encoder."):
            assert not p.requires_grad and p.grad is None, name
        else:
            assert p.grad is not None and torch.isfinite(p.grad).all(), name
            assert p.grad.abs().sum() > 0, f"{name} got a zero gradient"


def test_trainable_cnn_gets_gradients():
    model = _model("cnn_small", "radial", **{"model.encoder.trainable": True}).train()
    assert model.encoder.training
    _dummy_loss(model(_batch())).backward()
    for name, p in model.encoder.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


ARCHS = {  # name -> (height_mode, overrides): every lifting x projector
    "light": ("learned_softmax", {}),
    "sample_fg2": ("learned_softmax", {"model.projector": "fg2"}),
    "fg2_dagger": ("learned_softmax", {"model.projector": "fg2", "model.lifting": "fg2_cross_attention"}),
    "cross_mlp": ("learned_softmax", {"model.lifting": "fg2_cross_attention"}),
}


@pytest.mark.parametrize("arch", sorted(ARCHS))
def test_every_learned_tensor_is_registered(arch):
    """FG^2's public code left its BEV queries unregistered (nn.Parameter(...).to(device)): walk
    every module (the new lifting and projector modules included) for unregistered learned tensors."""
    mode, extra = ARCHS[arch]
    model = _model("cnn_small", mode, **extra)
    params = {id(p) for p in model.parameters()}
    for mod_name, mod in model.named_modules():
        for attr, v in vars(mod).items():
            if isinstance(v, torch.Tensor) and v.requires_grad:
                assert id(v) in params, f"{mod_name}.{attr} is a learned tensor but not registered"
    keys = model.state_dict().keys()
    saved = set(model.trainable_state_dict())
    for name, _ in model.named_parameters():  # every learned tensor is saved
        assert name in saved or name.startswith("encoder."), name
    assert "dustbin" in keys and model.dustbin.item() == 1.0
    if "model.lifting" in extra:
        assert "lifting.queries" in keys and model.lifting.queries.requires_grad
    else:
        assert "ground.pos" in keys and "lifting.aggregator.height_emb" in keys
        assert model.ground.pos.requires_grad


@pytest.mark.parametrize("arch", ["sample_fg2", "fg2_dagger", "cross_mlp"])
@pytest.mark.parametrize("camera", ["equirect", "pinhole"])
def test_fg2_architectures_train(arch, camera):
    """The fg2 projector and the cross-attention lifting: contract shapes, FP32, every trainable
    parameter gets a finite non-zero gradient, on panoramas and pinhole images."""
    mode, extra = ARCHS[arch]
    model = _model("cnn_small", mode, **extra).train()
    pred = model(_batch(camera=camera))
    n = 9
    assert pred["desc_grd"].shape == (2, 16, n, n) and pred["weights"].shape == (2, n, n, 3)
    torch.testing.assert_close(pred["desc_grd"].norm(dim=1), torch.ones(2, n, n))
    torch.testing.assert_close(pred["desc_sat"].norm(dim=1), torch.ones(2, n, n))
    assert all(v.dtype == torch.float32 for v in pred.values() if v.is_floating_point())
    if camera == "pinhole":
        valid = pred["valid_grd"]
        assert valid[:, :4].any() and not valid[:, 5:].any()
        assert (pred["weights"][~valid] == 0).all()
    _dummy_loss(pred).backward()
    for name, p in model.named_parameters():
        if not name.startswith("encoder."):
            assert p.grad is not None and torch.isfinite(p.grad).all(), name
            assert p.grad.abs().sum() > 0, f"{name} got a zero gradient"


def test_cross_attention_needs_its_own_height_softmax():
    with pytest.raises(ValueError, match="height_mode=learned_softmax"):
        _model("cnn_small", "radial", **{"model.lifting": "fg2_cross_attention"})
    with pytest.raises(ValueError, match="(known|valid): fg2_cross_attention, sample"):
        _model(**{"model.lifting": "bevformer"})
    with pytest.raises(ValueError, match="(known|valid): fg2, mlp"):
        _model(**{"model.projector": "conv"})


def test_train_mode_keeps_frozen_encoder_in_eval():
    model = _model("cnn_small").train()
    assert model.training and model.ground.training and not model.encoder.training


def test_pinhole_forward_marks_cells_behind_invalid():
    model = _model("cnn_small", "radial")
    pred = model(_batch(camera="pinhole"))
    valid = pred["valid_grd"]
    assert valid[:, :4].any() and not valid[:, 5:].any()  # rows 5..8 lie behind (y < 0)
    assert (pred["weights"][~valid] == 0).all()


def test_unknown_names_list_choices():
    # the config check (valid: ...) or the registry (known: ...) names every choice
    with pytest.raises(ValueError, match="(known|valid): cnn_circ, cnn_small, dinov2, oracle_sem, pointwise"):
        _model("resnet")
    known = ("(known|valid): learned_radial_gate, learned_softmax, radial, radial_normalised, "
             "radial_vertical, uniform")
    with pytest.raises(ValueError, match=known):
        _model("cnn_small", "mean")
    with pytest.raises(ValueError, match="(known|valid): denseflow, fg2, viewbridge"):
        _model(**{"model.backend": "nope"})


def test_bad_inputs_fail_clearly():
    with pytest.raises(ValueError, match="model.encoder.channels=16"):
        _model("dinov2", **{"model.encoder.channels": 16})
    with pytest.raises(ValueError, match=r"blocks \[23\] do not exist"):
        _model("dinov2", **{"model.encoder.hf_config": "{hidden_size: 32, num_hidden_layers: 12}"})
    model = _model()
    batch = _batch()
    with pytest.raises(ValueError, match=r"batch\['sat'\]"):
        model({"grd": batch["grd"]})
    batch["camera"] = ["equirect", "pinhole"]
    with pytest.raises(ValueError, match="one of"):
        model(batch)
    with pytest.raises(ValueError, match="divisible"):
        _model(**{"model.planar_heads": 3})
