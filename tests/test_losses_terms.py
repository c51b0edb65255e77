"""Every loss term on hand-computable cases (CPU, tiny shapes)."""

import math

import torch

from geosem.geometry import SE2, BEVGrid, SatelliteCanvas
from geosem.losses.base import flat_cell, positives_grd_to_sat, positives_sat_to_grd, vce_loss
from geosem.losses.bev_targets import lift_grd_to_bev, sat_to_grid, warp_grd_to_sat, warp_sat_to_grd
from geosem.losses.geometry import (
    depth_to_feature_map,
    ground_depth_losses,
    height_loss,
    height_target,
    radial_soft_target,
)
from geosem.losses.hard_negative import directional_hn
from geosem.losses.semantic import js_divergence, macro_soft_ce

GRID = BEVGrid()  # 41 cells, pitch 71/40
# a 164-px tile at (71/40)/4 m/px: its 41 x 41 cells coincide with the ground cells at identity
CANVAS = SatelliteCanvas(164, 164, 71 / 160)


def test_vce_is_the_translation_error_and_skips_invalid_samples():
    T_gt = SE2.from_yaw_t(torch.tensor([30.0, 30.0]), torch.tensor([[1.0, 2.0], [0.0, 0.0]]))
    T_hat = SE2.from_yaw_t(torch.tensor([30.0, 100.0]), torch.tensor([[4.0, 6.0], [50.0, 0.0]]))
    loss = vce_loss(T_hat, T_gt, torch.tensor([True, False]))
    assert abs(float(loss) - 5.0) < 1e-5


def test_vce_of_a_rotation_about_the_camera():
    T_gt = SE2.identity(1)
    T_hat = SE2.from_yaw_t(torch.tensor([180.0]), torch.zeros(1, 2))
    pts = torch.stack(torch.meshgrid(torch.linspace(-2.5, 2.5, 10), torch.linspace(-2.5, 2.5, 10),
                                     indexing="ij"), -1).reshape(-1, 2)
    expected = (2 * pts.norm(dim=-1)).mean()
    assert abs(float(vce_loss(T_hat, T_gt, torch.tensor([True]))) - float(expected)) < 1e-4


def test_infonce_positive_shifts_by_one_cell_for_one_pitch():
    xy_grd = GRID.cell_centres_m().reshape(1, -1, 2)
    xy_sat = CANVAS.cell_centres_m(41).reshape(1, -1, 2)
    assert torch.allclose(xy_grd, xy_sat, atol=1e-4)  # coincident grids at identity
    j0, in0 = positives_grd_to_sat(xy_grd, SE2.identity(1), CANVAS, 41)
    assert torch.equal(j0[0], torch.arange(41 * 41))
    east = SE2.from_yaw_t(torch.zeros(1), torch.tensor([[71 / 40, 0.0]]))
    j1, in1 = positives_grd_to_sat(xy_grd, east, CANVAS, 41)
    cols = torch.arange(41 * 41) % 41
    keep = cols < 40
    assert torch.equal(j1[0][keep], j0[0][keep] + 1) and not in1[0][~keep].any()
    # the continuous position moves by exactly one cell (FG^2's 41/71 cells/m would give 1.025)
    rc = CANVAS.metres_to_cell(east.apply(xy_grd), 41) - CANVAS.metres_to_cell(xy_grd, 41)
    assert torch.allclose(rc[..., 1], torch.ones(1), atol=1e-4)
    # satellite -> ground: a satellite cell maps one column to the left in the ground grid
    k1, _ = positives_sat_to_grd(xy_sat, east, GRID)
    assert torch.equal(k1[0][cols > 0], torch.arange(41 * 41)[cols > 0] - 1)


def test_flat_cell_rounds_and_flags_outside():
    j, inside = flat_cell(torch.tensor([[[0.4, 1.6], [-0.6, 0.0], [2.0, 2.49]]]), 3)
    assert j[0, 0] == 2 and inside.tolist() == [[True, False, True]] and j[0, 2] == 8


def test_height_target_is_the_normalised_gaussian():
    h = torch.full((1, 8, 8), 0.37)
    t = height_target(h, 4, 11, 0.75)
    k = torch.arange(11.0)
    g = torch.exp(-((k - 3.7) ** 2) / (2 * 0.75**2))
    assert torch.allclose(t[0, :, 2, 1], g / g.sum(), atol=1e-6)
    assert torch.allclose(t.sum(1), torch.ones(1, 4, 4))


def _height_case(weights):
    height = torch.full((1, 164, 164), 0.5)
    valid = torch.ones(1, 41, 41, dtype=torch.bool)
    return height_loss(weights, height, valid, SE2.identity(1), GRID, CANVAS, 41)


def test_height_loss_uniform_weights_is_one_and_eps_floor():
    assert abs(float(_height_case(torch.full((1, 41, 41, 11), 1 / 11))) - 1.0) < 1e-5
    zero = float(_height_case(torch.zeros(1, 41, 41, 11)))
    assert abs(zero - (-math.log(1e-8) / math.log(11))) < 1e-3


def test_height_loss_matches_cross_entropy_and_ignores_cells_off_the_tile():
    target = height_target(torch.full((1, 164, 164), 0.5), 41, 11, 0.75)[0, :, 0, 0]
    w = target.clamp_min(1e-3)
    expected = -(target * w.log()).sum() / math.log(11)
    weights = w.expand(1, 41, 41, 11).clone()
    height = torch.full((1, 164, 164), 0.5)
    T = SE2.from_yaw_t(torch.zeros(1), torch.tensor([[20 * 71 / 40, 0.0]]))  # half the grid off the tile
    weights[:, :, 21:] = 0.0  # those cells are off the tile: they must not count
    loss = height_loss(weights, height, torch.ones(1, 41, 41, dtype=torch.bool), T, GRID, CANVAS, 41)
    assert abs(float(loss) - float(expected)) < 1e-4


def test_radial_soft_target_splits_linearly():
    step = 35 / 63
    t = radial_soft_target(torch.tensor([2.25 * step, 40.0, 0.0]), 64, 35.0)
    assert torch.allclose(t[0, 2:4], torch.tensor([0.75, 0.25]), atol=1e-5)
    assert abs(float(t[0].sum()) - 1) < 1e-6
    assert t[1, 63] == 1 and t[2, 0] == 1


def test_depth_min_pooling():
    d = torch.full((1, 4, 4), 10.0)
    d[0, 0, 1] = 5.0
    valid = torch.ones(1, 4, 4, dtype=torch.bool)
    valid[0, 2:, 2:] = False
    dm, ok = depth_to_feature_map(d, valid, (2, 2))
    assert dm[0, 0, 0] == 5.0 and dm[0, 1, 1] > 1e5 and ok.tolist() == [[[True, True], [True, False]]]


def test_ground_depth_losses_hand_values():
    pred = {"surface_logit": torch.zeros(1, 1, 2, 2), "radial_logits": torch.zeros(1, 8, 2, 2),
            "depth_mean": torch.full((1, 1, 2, 2), 12.0), "depth_std": torch.full((1, 1, 2, 2), 2.0)}
    out = ground_depth_losses(pred, torch.full((1, 4, 4), 10.0), torch.ones(1, 4, 4, dtype=torch.bool), 35.0)
    assert abs(float(out["surface"]) - math.log(2)) < 1e-5
    assert abs(float(out["radial_dist"]) - math.log(8)) < 1e-5
    assert abs(float(out["depth"]) - 2.0) < 1e-5
    assert abs(float(out["uncertainty"]) - (1.0 + math.log(2))) < 1e-5


def test_surface_target_is_zero_beyond_the_range():
    pred = {"surface_logit": torch.full((1, 1, 1, 1), 3.0), "radial_logits": torch.zeros(1, 8, 1, 1),
            "depth_mean": torch.ones(1, 1, 1, 1), "depth_std": torch.ones(1, 1, 1, 1)}
    out = ground_depth_losses(pred, torch.full((1, 2, 2), 50.0), torch.ones(1, 2, 2, dtype=torch.bool), 35.0)
    assert abs(float(out["surface"]) - (3.0 + math.log1p(math.exp(-3.0)))) < 1e-5
    assert float(out["depth"]) == 0.0  # no in-range cell


def test_macro_ce_balances_classes():
    # per-cell losses: class-0 cells -log 0.5, class-1 cells -log 0.25, whatever their counts
    def case(n0, n1):
        n = n0 + n1
        y = torch.zeros(1, 3, 1, n)
        y[0, 0, 0, :n0], y[0, 1, 0, n0:] = 1.0, 1.0
        p = torch.zeros(1, 3, 1, n)
        p[0, :, 0, :n0] = torch.tensor([0.5, 0.25, 0.25])[:, None]
        p[0, :, 0, n0:] = torch.tensor([0.5, 0.25, 0.25])[:, None]
        return macro_soft_ce(p.log(), y, torch.ones(1, 1, n, dtype=torch.bool))
    expected = 0.5 * (math.log(2) + math.log(4))  # class 2 has no mass: not averaged
    assert abs(float(case(90, 10)) - expected) < 1e-5 and abs(float(case(10, 90)) - expected) < 1e-5


def test_macro_ce_ignores_invalid_cells():
    y = torch.zeros(1, 2, 1, 2)
    y[0, 0] = 1.0
    logits = torch.tensor([[[[0.0, 100.0]], [[0.0, -100.0]]]])
    valid = torch.tensor([[[True, False]]])
    assert abs(float(macro_soft_ce(logits, y, valid)) - math.log(2)) < 1e-5


def test_js_zero_for_identical_and_log2_for_disjoint():
    p = torch.softmax(torch.randn(2, 3, 4, 4), 1)
    valid = torch.ones(2, 4, 4, dtype=torch.bool)
    assert float(js_divergence(p, p, valid)) < 1e-6
    a, b = torch.zeros(1, 3, 2, 2), torch.zeros(1, 3, 2, 2)
    a[:, 0], b[:, 2] = 1.0, 1.0
    assert abs(float(js_divergence(a, b, torch.ones(1, 2, 2, dtype=torch.bool))) - math.log(2)) < 1e-6


def test_hard_negative_hand_value():
    n = 5
    logits = torch.arange(25.0).reshape(1, 1, 25) / 10  # one anchor; cell k has logit k / 10
    cand_cls = torch.zeros(1, 25, dtype=torch.long)
    cand_cls[0, [0, 4, 20, 22, 24, 12]] = 1  # same class as the anchor
    kw = dict(valid_y=torch.ones(1, 25, dtype=torch.bool), anchor_ok=torch.ones(1, 1, dtype=torch.bool),
              alpha=torch.ones(1, 1), anchor_cls=torch.ones(1, 1, dtype=torch.long), cand_cls=cand_cls,
              cand_ok=torch.ones(1, 25, dtype=torch.bool), radius=1)
    # positive on cell (2, 2) = 12: the 3x3 block around it is excluded; top-2 of {0, 4, 20, 22, 24}
    loss = directional_hn(logits, torch.tensor([[[2.0, 2.0]]]), n, topk=2, **kw)
    s = 1.2
    assert abs(float(loss) - (math.log(math.exp(s) + math.exp(2.4) + math.exp(2.2)) - s)) < 1e-5
    # bilinear soft positive at row 2.6: 0.4 * 1.2 + 0.6 * 1.7; block around (3, 2) now hides 22
    loss = directional_hn(logits, torch.tensor([[[2.6, 2.0]]]), n, topk=2, **kw)
    s = 0.4 * 1.2 + 0.6 * 1.7
    assert abs(float(loss) - (math.log(math.exp(s) + math.exp(2.4) + math.exp(2.0)) - s)) < 1e-5
    # no same-class candidate: the loss of the anchor is 0
    none_kw = {**kw, "cand_ok": torch.zeros(1, 25, dtype=torch.bool)}
    assert abs(float(directional_hn(logits, torch.tensor([[[2.0, 2.0]]]), n, topk=2, **none_kw))) < 1e-6
    # an anchor whose positive falls outside the grid is excluded (zero weight -> zero loss)
    assert float(directional_hn(logits, torch.tensor([[[4.6, 2.0]]]), n, topk=2, **kw)) == 0.0


def test_hard_negative_weights_anchors():
    logits = torch.randn(1, 2, 25)
    pos = torch.tensor([[[0.0, 0.0], [4.0, 4.0]]])

    def hn(lg, p, alpha):
        a = lg.shape[1]
        return float(directional_hn(
            lg, p, 5, torch.ones(1, 25, dtype=torch.bool), torch.ones(1, a, dtype=torch.bool), alpha,
            torch.zeros(1, a, dtype=torch.long), torch.zeros(1, 25, dtype=torch.long),
            torch.ones(1, 25, dtype=torch.bool), topk=32, radius=1))
    l0, l1 = hn(logits[:, :1], pos[:, :1], torch.ones(1, 1)), hn(logits[:, 1:], pos[:, 1:], torch.ones(1, 1))
    assert l0 > 0 and l1 > 0
    assert abs(hn(logits, pos, torch.tensor([[1.0, 0.0]])) - l0) < 1e-5
    assert abs(hn(logits, pos, torch.tensor([[1.0, 3.0]])) - (l0 + 3 * l1) / 4) < 1e-5


def test_sat_to_grid_area_and_bilinear():
    v = torch.arange(16.0).reshape(1, 1, 4, 4)
    assert torch.allclose(sat_to_grid(v, 2), torch.tensor([[[[2.5, 4.5], [10.5, 12.5]]]]))
    assert sat_to_grid(v, 2, mode="bilinear").shape == (1, 1, 2, 2)


def test_lift_pinhole_pixel_to_its_cell():
    K = torch.tensor([[[100.0, 0.0, 3.0], [0.0, 100.0, 2.0], [0.0, 0.0, 1.0]]])
    depth = torch.zeros(1, 5, 7)
    valid = torch.zeros(1, 5, 7, dtype=torch.bool)
    depth[0, 2, 3], valid[0, 2, 3] = 10.0, True  # principal point: looks straight forward
    depth[0, 2, 4], valid[0, 2, 4] = 10.0, True  # 0.01 rad to the right: same cell
    values = torch.zeros(1, 1, 5, 7)
    values[0, 0, 2, 3], values[0, 0, 2, 4] = 1.0, 3.0
    bev, vis = lift_grd_to_bev(values, depth, valid, K, GRID)
    row = round((35.5 - 10.0) / (71 / 40))  # 14
    assert vis.sum() == 1 and vis[0, row, 20] == 1 and abs(float(bev[0, 0, row, 20]) - 2.0) < 1e-6


def test_lift_equirect_forward_and_right():
    depth = torch.full((1, 4, 8), 10.0)
    valid = torch.zeros(1, 4, 8, dtype=torch.bool)
    valid[0, 1, 4] = True  # azimuth 22.5 deg, elevation +22.5 deg
    valid[0, 2, 6] = True  # azimuth 112.5 deg, elevation -22.5 deg
    bev, vis = lift_grd_to_bev(torch.ones(1, 1, 4, 8), depth, valid, "equirect", GRID)
    assert vis.sum() == 2
    assert vis[0, 15, 22] == 1  # x = 3.54 m, y = 8.54 m
    assert vis[0, 22, 25] == 1  # x = 8.54 m, y = -3.54 m: right and slightly behind


def test_warps_identity_and_one_pitch_shift():
    field = torch.randn(1, 2, 41, 41)
    T0 = SE2.identity(1)
    out, valid = warp_sat_to_grd(field, T0, GRID, CANVAS)
    assert valid.all() and torch.allclose(out, field, atol=1e-4)
    east = SE2.from_yaw_t(torch.zeros(1), torch.tensor([[71 / 40, 0.0]]))
    out, valid = warp_sat_to_grd(field, east, GRID, CANVAS)
    assert torch.allclose(out[..., :40], field[..., 1:], atol=1e-4)
    back, valid_b = warp_grd_to_sat(field, east, GRID, CANVAS)
    assert torch.allclose(back[..., 1:], field[..., :40], atol=1e-4) and not valid_b[..., 0].any()
