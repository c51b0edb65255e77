"""``height_mode=radial_normalised`` (non-default, not in the paper): the radial likelihood
renormalised over each column's heights, with a floor that keeps empty columns empty."""

from __future__ import annotations

import pytest
import torch

from geosem.models.build import build_model
from geosem.models.heads import RadialNormalisedWeights
from geosem.models.lifting import LiftGrid
from geosem.models.testing import TINY_SIZES, random_batch, tiny_config

pytestmark = pytest.mark.usefixtures("one_thread")


class _Cfg:
    radial_norm_floor = 0.1


def _lg(valid):
    return LiftGrid(grid=torch.zeros(1), valid=valid, wrap=True)


def test_columns_with_mass_sum_to_one_and_empty_columns_stay_small():
    ell = torch.tensor([[[[0.02, 0.06, 0.12], [0.001, 0.002, 0.0], [0.3, 0.3, 0.3]]]])  # [1, 1, 3, 3]
    valid = torch.tensor([[[[True, True, True], [True, True, True], [True, False, True]]]])
    w = RadialNormalisedWeights(_Cfg(), 4).weights(None, None, _lg(valid), ell)
    torch.testing.assert_close(w[0, 0, 0], torch.tensor([0.1, 0.3, 0.6]))  # mass 0.2 >= floor
    torch.testing.assert_close(w[0, 0, 1], torch.tensor([0.01, 0.02, 0.0]))  # mass below the floor
    torch.testing.assert_close(w[0, 0, 2], torch.tensor([0.5, 0.0, 0.5]))  # invalid query: weight 0


def test_bad_floor_and_missing_likelihood_fail_clearly():
    class Bad:
        radial_norm_floor = 0.0

    with pytest.raises(ValueError, match="radial_norm_floor"):
        RadialNormalisedWeights(Bad(), 4)
    with pytest.raises(ValueError, match="radial likelihood"):
        one = _lg(torch.ones(1, 1, 1, 1, dtype=torch.bool))
        RadialNormalisedWeights(_Cfg(), 4).weights(None, None, one, None)


def test_model_with_radial_normalised_trains():
    torch.manual_seed(0)
    model = build_model(tiny_config("cnn_small", "radial_normalised")).train()
    grd_hw, sat_hw = TINY_SIZES["cnn_small"]
    pred = model(random_batch(2, grd_hw, sat_hw, "equirect"))
    assert "likelihood" in pred and pred["weights"].shape == (2, 9, 9, 3)
    s = pred["weights"].sum(-1)
    assert (s <= 1.0 + 1e-5).all() and (s > 0).any()
    pred["desc_grd"].sum().backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.radial.parameters())
