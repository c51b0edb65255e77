"""Closed-form weighted Procrustes, RANSAC and pose prediction from a pred dict."""

import math

import pytest
import torch

from geosem.config import load_config
from geosem.geometry import SE2
from geosem.geometry.se2 import angle_error_deg
from geosem.pose.predict import predict_pose, sat_cell_centres
from geosem.pose.procrustes import weighted_procrustes
from geosem.pose.ransac import distinct_triplets, ransac_pose


@pytest.mark.parametrize("yaw", [0.0, 37.0, -120.0, 179.99, -179.99, 180.0])
def test_procrustes_recovers_known_pose(yaw):
    T = SE2.from_yaw_t(torch.tensor([yaw, yaw]), torch.tensor([[3.0, -7.5], [-20.0, 11.0]]))
    g = torch.randn(2, 64, 2, generator=torch.Generator().manual_seed(0)) * 20
    T_hat, ok = weighted_procrustes(g, T.apply(g), torch.rand(2, 64) + 0.1)
    assert ok.all()
    assert torch.allclose(T_hat.R, T.R, atol=1e-4) and torch.allclose(T_hat.t, T.t, atol=1e-4)
    assert (angle_error_deg(T_hat.yaw_deg, torch.tensor(yaw)) < 1e-3).all()


def test_procrustes_compass_convention():
    # ground forward (0, 1) seen at east (1, 0) means yaw = +90 (clockwise)
    g = torch.tensor([[[0.0, 0.0], [0.0, 1.0], [1.0, 0.0]]])
    s = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [0.0, -1.0]]])
    T, ok = weighted_procrustes(g, s, torch.ones(1, 3))
    assert ok.all() and abs(float(T.yaw_deg[0]) - 90.0) < 1e-4


def test_degenerate_sample_is_flagged_without_touching_others():
    T = SE2.from_yaw_t(torch.tensor([30.0, 30.0, 30.0]), torch.tensor([[1.0, 2.0]] * 3))
    g = torch.randn(3, 16, 2) * 5
    g[1] = 4.0  # all points identical
    s = T.apply(g)
    c = torch.rand(3, 16) + 0.1
    c[2] = 0.0  # all weights zero
    g.requires_grad_(True)
    c.requires_grad_(True)
    T_hat, ok = weighted_procrustes(g, s, c)
    assert ok.tolist() == [True, False, False]
    assert torch.allclose(T_hat.R[1:], torch.eye(2).expand(2, 2, 2)) and (T_hat.t[1:] == 0).all()
    assert torch.allclose(T_hat.t[0], T.t[0], atol=1e-4)
    (T_hat.R.sum() + T_hat.t.sum()).backward()
    assert torch.isfinite(g.grad).all() and torch.isfinite(c.grad).all()


def test_distinct_triplets():
    tri = distinct_triplets(4, 500, 5, torch.Generator().manual_seed(0))
    assert tri.min() >= 0 and tri.max() < 5
    assert ((tri[..., 0] != tri[..., 1]) & (tri[..., 0] != tri[..., 2]) & (tri[..., 1] != tri[..., 2])).all()


def _match_matrix(T: SE2, n_cells: int, outlier_share: float, seed: int):
    """P with one entry per ground cell: inliers at the true sat cell, outliers anywhere."""
    gen = torch.Generator().manual_seed(seed)
    xy_grd = (torch.rand(1, n_cells, 2, generator=gen) - 0.5) * 60
    xy_sat_true = T.apply(xy_grd)
    out = torch.rand(n_cells, generator=gen) < outlier_share
    xy_wrong = (torch.rand(1, n_cells, 2, generator=gen) - 0.5) * 80
    xy_sat = torch.where(out[None, :, None], xy_wrong, xy_sat_true)
    P = torch.eye(n_cells)[None] * 0.5  # sat cell i <-> ground cell i
    return P, xy_sat, xy_grd, out


def test_ransac_recovers_pose_with_half_outliers():
    T = SE2.from_yaw_t(torch.tensor([-150.0]), torch.tensor([[4.0, -6.0]]))
    P, xy_sat, xy_grd, out = _match_matrix(T, 200, 0.5, 0)
    assert 0.4 < out.float().mean() < 0.6
    # a second, degenerate sample (P all zero) must not disturb the first
    P2 = torch.cat([P, torch.zeros_like(P)])
    T_hat, ok = ransac_pose(P2, xy_sat.expand(2, -1, -1), xy_grd.expand(2, -1, -1), rounds=3, matches=200,
                            hypotheses=50, generator=torch.Generator().manual_seed(0))
    assert ok.tolist() == [True, False]
    assert torch.allclose(T_hat.t[0], T.t[0], atol=1e-3)
    assert float(angle_error_deg(T_hat.yaw_deg[0], torch.tensor(-150.0))) < 1e-3
    assert torch.allclose(T_hat.R[1], torch.eye(2))


def test_ransac_is_reproducible_with_a_generator():
    T = SE2.from_yaw_t(torch.tensor([10.0]), torch.tensor([[1.0, 1.0]]))
    P, xy_sat, xy_grd, _ = _match_matrix(T, 100, 0.6, 1)
    P = P + 0.001
    runs = [ransac_pose(P, xy_sat, xy_grd, rounds=2, matches=256, hypotheses=20,
                        generator=torch.Generator().manual_seed(5))[0].t for _ in range(2)]
    assert torch.equal(runs[0], runs[1])


def _pred_for_pose(cfg, yaw_deg: float, xy, mpp: float, hs: int = 64):
    """Descriptors that match each ground cell to the sat cell nearest its true position."""
    from geosem.geometry import BEVGrid
    from geosem.losses.base import positives_grd_to_sat
    from geosem.pose.predict import sat_canvas

    grid = BEVGrid(**cfg.model.grid)
    n = grid.n
    batch = {"sat": torch.zeros(1, 3, hs, hs), "sat_mpp": torch.tensor([mpp]),
             "gt_yaw_deg": torch.tensor([yaw_deg]), "gt_xy_m": torch.tensor([xy])}
    T = SE2.from_yaw_t(batch["gt_yaw_deg"], batch["gt_xy_m"])
    j, inside = positives_grd_to_sat(grid.cell_centres_m().reshape(1, -1, 2), T, sat_canvas(batch), n)
    d = n * n
    desc_sat = torch.eye(d)[None]  # [1, D = Ns, Ns]
    desc_grd = torch.zeros(1, d, d)
    desc_grd[0, j[0], torch.arange(d)] = 1.0
    pred = {"desc_sat": desc_sat.reshape(1, d, n, n), "desc_grd": desc_grd.reshape(1, d, n, n),
            "valid_sat": torch.ones(1, n, n, dtype=torch.bool), "valid_grd": inside.reshape(1, n, n),
            "dustbin": torch.tensor(1.0)}
    return pred, batch, T


@pytest.mark.parametrize("ransac", [False, True])
def test_predict_pose_from_pred(ransac):
    # pitch 1.75 m on both grids (like GS-FG^2's 1.775 m): quantisation stays under the 2.5 m
    # refinement threshold
    cfg = load_config(overrides=["model.grid.n=9", "model.grid.extent=7.0", "model.num_correspondences=64",
                                 "eval.ransac_rounds=2", "eval.ransac_matches=256",
                                 "eval.ransac_hypotheses=20"])
    pred, batch, T = _pred_for_pose(cfg, 60.0, [1.0, -0.5], 16 / 64)
    T_hat, ok = predict_pose(pred, batch, cfg, ransac=ransac, generator=torch.Generator().manual_seed(0))
    assert ok.all()
    # the fit through many quantised cells is much better than one cell
    assert float((T_hat.t - T.t).norm()) < 0.2
    assert float(angle_error_deg(T_hat.yaw_deg, T.yaw_deg)) < 1.0


def test_sat_cell_centres_match_the_canvas_per_sample():
    from geosem.geometry import SatelliteCanvas

    batch = {"sat": torch.zeros(2, 3, 64, 64), "sat_mpp": torch.tensor([0.5, 1.25])}
    xy = sat_cell_centres(batch, 8)
    for b, mpp in enumerate([0.5, 1.25]):
        ref = SatelliteCanvas(64, 64, mpp).cell_centres_m(8).reshape(-1, 2)
        assert torch.allclose(xy[b], ref, atol=1e-5)
    assert math.isclose(float(xy[1, 0, 0]), -(32 - 4) * 1.25, abs_tol=1e-5)


def test_gemm_residuals_match_the_direct_formula():
    from geosem.pose.ransac import residuals, squared_residuals_gemm

    gen = torch.Generator().manual_seed(3)
    T = SE2.from_yaw_t(torch.rand(6, generator=gen) * 360, torch.randn(6, 2, generator=gen) * 10)
    R, t = T.R.reshape(2, 3, 2, 2), T.t.reshape(2, 3, 2)
    g, s = torch.randn(2, 50, 2, generator=gen) * 30, torch.randn(2, 50, 2, generator=gen) * 30
    direct = residuals(R, t, g, s)
    assert torch.allclose(torch.sqrt(squared_residuals_gemm(R, t, g, s)), direct, atol=5e-2)
    assert torch.allclose(squared_residuals_gemm(R, t, g, s), direct**2, rtol=1e-4, atol=2e-2)
