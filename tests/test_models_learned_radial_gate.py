"""``height_mode=learned_radial_gate`` (non-default, not in the paper): the radial likelihood as a
gate on the learned height softmax, on analytic inputs."""

from __future__ import annotations

import pytest
import torch

from geosem.models.build import build_model
from geosem.models.heads import LearnedRadialGateWeights
from geosem.models.testing import TINY_SIZES, random_batch, tiny_config

pytestmark = pytest.mark.usefixtures("one_thread")


class _Cfg:
    radial_gate_floor = 0.01
    vertical_hidden = 4

    class grid:
        n_z = 3


def _gate(floor=0.01):
    cfg = _Cfg()
    cfg.radial_gate_floor = floor
    return LearnedRadialGateWeights(cfg, 4)


def test_gate_picks_the_likely_height_and_keeps_the_learned_weights_where_ell_is_empty():
    s = torch.tensor([[[[0.2, 0.3, 0.5], [0.2, 0.3, 0.5]]]])  # [1, 1, 2, 3]
    ell = torch.tensor([[[[0.0, 0.9, 0.0], [0.0, 0.0, 0.0]]]])
    valid = torch.ones(1, 1, 2, 3, dtype=torch.bool)
    w = _gate(1e-6).gate(s, ell, valid)
    assert w[0, 0, 0, 1] > 0.999  # ell selects the middle height
    torch.testing.assert_close(w[0, 0, 1], s[0, 0, 1])  # empty likelihood: the learned softmax


def test_gate_columns_sum_to_one_and_invalid_heights_get_zero():
    s = torch.tensor([[[[0.5, 0.5, 0.0]]]])
    ell = torch.tensor([[[[0.3, 0.1, 0.7]]]])
    valid = torch.tensor([[[[True, True, False]]]])
    w = _gate(0.1).gate(s, ell, valid)
    torch.testing.assert_close(w[0, 0, 0], torch.tensor([0.4 / 0.6, 0.2 / 0.6, 0.0]))


def test_bad_floor_fails_clearly():
    with pytest.raises(ValueError, match="radial_gate_floor"):
        _gate(0.0)


def test_model_with_learned_radial_gate_trains_both_heads():
    torch.manual_seed(0)
    model = build_model(tiny_config("cnn_small", "learned_radial_gate")).train()
    grd_hw, sat_hw = TINY_SIZES["cnn_small"]
    pred = model(random_batch(2, grd_hw, sat_hw, "equirect"))
    s = pred["weights"].sum(-1)
    valid = pred["valid_grd"]
    torch.testing.assert_close(s[valid], torch.ones_like(s[valid]))
    pred["desc_grd"].sum().backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.radial.parameters())
    assert model.lifting.aggregator.fc1.weight.grad.abs().sum() > 0
