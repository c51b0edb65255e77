"""Every FG^2-family back end on FG^2's KITTI front half-grid (``model.grid.front_only``): a pinhole
batch gives ``rows x n`` ground fields, finite losses with gradients, a pose; at paper size the
KITTI configs count exactly the parameters of the VIGOR ones minus the 20 x 41 rear cells."""

from __future__ import annotations

import pytest
import torch

from geosem.config import load_config
from geosem.models.build import build_model
from geosem.models.testing import TINY_SIZES, random_batch, random_targets, tiny_config

pytestmark = pytest.mark.usefixtures("one_thread")

FRONT = {"model.grid.front_only": True, "model.grid.extent": 49.5, "model.grid.z_min": -12.5,
         "model.grid.z_max": 12.5, "loss.beta": 1.0}
VARIANTS = {
    "gs_fg2": ("radial", {}),
    "fg2_dagger": ("learned_softmax", {"model.lifting": "fg2_cross_attention", "loss.geometry": False,
                                       "loss.semantic": False, "loss.hard_negative": False}),
    "gs_viewbridge": ("radial_vertical", {"model.backend": "viewbridge"}),
    "viewbridge": ("learned_softmax", {
        "model.backend": "viewbridge", "model.viewbridge.variant": "viewbridge",
        "model.lifting": "viewbridge_cross_attention", "loss.geometry": False, "loss.semantic": False,
        "loss.hard_negative": False, "loss.vertical_height": True}),
}


def _batch(b=2, seed=0):
    grd_hw, sat_hw = TINY_SIZES["cnn_small"]
    batch = random_targets(random_batch(b, grd_hw, sat_hw, camera="pinhole", seed=seed), grd_hw, sat_hw, seed)
    batch["gt_xy_m"] = batch["gt_xy_m"] * 0.5
    batch["gt_yaw_deg"] = batch["gt_yaw_deg"] / 18.0  # +-10 deg, as KITTI's noise
    return batch


@pytest.mark.parametrize("name", sorted(VARIANTS))
def test_front_grid_forward_loss_and_pose(name):
    mode, extra = VARIANTS[name]
    torch.manual_seed(0)
    model = build_model(tiny_config("cnn_small", mode, **{**FRONT, **extra})).train()
    batch = _batch()
    pred = model(batch)
    d = pred["desc_grd"]
    assert d.shape[-2:] == (5, 9) and pred["valid_grd"].shape == (2, 5, 9)  # n = 9: 5 rows in front
    assert pred["desc_sat"].shape[-2:] == (9, 9)  # the satellite grid stays n x n
    assert pred["valid_grd"][:, :-1].any()  # the camera row (y = 0) is never in front of a pinhole
    assert not pred["valid_grd"][:, -1].any()
    out = model.loss(pred, dict(batch, _draw_seed=torch.tensor([1, 2])))
    assert torch.isfinite(out["total"])
    out["total"].backward()
    grads = [p.grad for p in model.parameters() if p.requires_grad]
    assert sum(int(g is not None and bool(g.abs().sum() > 0)) for g in grads) > len(grads) // 2
    T, ok = model.predict_pose({k: v.detach() for k, v in pred.items()}, batch, ransac=False)
    assert ok.shape == (2,) and torch.isfinite(T.t).all() and torch.isfinite(T.yaw_deg).all()


def _trainable(name):
    over = ["model.encoder.name=pointwise", "model.encoder.channels=1024", "model.encoder.trainable=false"]
    model = build_model(load_config(name, over))
    return sum(p.numel() for k, p in model.named_parameters() if not k.startswith("encoder."))


@pytest.mark.parametrize("kitti,vigor", [("kitti_pm10_fg2_dagger", "vigor_cross_unknown_fg2_dagger"),
                                         ("kitti_pm10_gs_fg2", "vigor_cross_unknown_gs_fg2")])
def test_paper_size_kitti_configs_drop_the_rear_cells_only(kitti, vigor):
    """FG^2-dagger: 41 x 41 -> 21 x 41 learned BEV queries of 1024 channels; GS-FG^2: the planar
    blocks' 2-D position embedding (1024 wide) shrinks the same way. Nothing else changes."""
    rear = (41 * 41 - 21 * 41) * 1024  # 839,680
    assert _trainable(vigor) - _trainable(kitti) == rear
