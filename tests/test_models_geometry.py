"""Lifting geometry: seam wrap, pinhole projection, radial likelihood, roll equivariance."""

from __future__ import annotations

import math

import pytest
import torch

from geosem.geometry import SE2, BEVGrid, roll_yaw_deg
from geosem.models.build import build_model
from geosem.models.lifting import Lifter
from geosem.models.radial import bin_centres, interp_bins, radial_likelihood
from geosem.models.testing import random_batch, tiny_config

PANO = {"camera": ["equirect"]}


pytestmark = pytest.mark.usefixtures("one_thread")


def _periodic_bilinear(col_values: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Reference: linear interpolation of a periodic row of column values at normalised ``u``."""
    w = col_values.numel()
    x = (u + 1.0) * w / 2.0 - 0.5  # continuous column, centres at integers
    j0 = torch.floor(x)
    f = x - j0
    j0 = j0.long() % w
    return (1 - f) * col_values[j0] + f * col_values[(j0 + 1) % w]


def test_seam_is_sampled_continuously():
    grid = BEVGrid(n=41, n_z=11)
    lifter = Lifter(grid)
    h, w = 4, 16
    cols = torch.zeros(w)
    cols[0], cols[-1] = 4.0, 2.0  # distinct columns on both sides of the seam
    feat = cols.view(1, 1, 1, w).expand(1, 1, h, w).contiguous()
    lg = lifter.grid_for(PANO, (h, w), 1)
    f3d = lifter.lift(feat, lg)[0, 0]  # [n, n, n_z]
    # the query straight behind the camera (row n-1, col 20, z = 0) looks at u = +-1: the seam
    assert f3d[40, 20, 5].item() == pytest.approx(3.0)  # (4 + 2) / 2; FG^2's code read 2.0 (zeros)
    # every query at z = 0 matches periodic interpolation of the column values
    q = grid.queries()[..., 5, :]
    u = torch.atan2(q[..., 0], q[..., 1]) / math.pi
    expected = _periodic_bilinear(cols, u)
    ok = q[..., :2].norm(dim=-1) > 0
    torch.testing.assert_close(f3d[..., 5][ok], expected[ok], atol=1e-5, rtol=0)


def test_point_due_forward_lands_on_centre_column_and_up_on_top_row():
    grid = BEVGrid(n=41, n_z=11)
    lifter = Lifter(grid)
    h, w = 8, 16
    col = torch.arange(w, dtype=torch.float32).view(1, 1, 1, w).expand(1, 1, h, w)
    row = torch.arange(h, dtype=torch.float32).view(1, 1, h, 1).expand(1, 1, h, w)
    f3d = lifter.lift(torch.cat([col, row], 1), lifter.grid_for(PANO, (h, w), 1))[0]
    assert f3d[0, 0, 20, 5].item() == pytest.approx((w - 1) / 2)  # row 0 = forward, x = 0: centre col
    assert f3d[0, 20, 40, 5].item() == pytest.approx(w * 3 / 4 - 0.5)  # due right: azimuth +90
    assert f3d[1, 0, 20, 5].item() == pytest.approx((h - 1) / 2)  # horizon: middle row
    assert f3d[1, 0, 20, 10].item() < (h - 1) / 2  # above the camera: towards the top row


def test_pinhole_projection_and_validity():
    grid = BEVGrid(n=41, n_z=11)
    lifter = Lifter(grid)
    hg, wg, h, w = 32, 64, 8, 16
    batch = random_batch(1, (hg, wg), (16, 16), camera="pinhole")
    col = torch.arange(w, dtype=torch.float32).view(1, 1, 1, w).expand(1, 1, h, w).contiguous()
    lg = lifter.grid_for(batch, (h, w), 1)
    assert not lg.wrap and lg.grid.shape == (1, 41 * 41, 11, 2)
    valid = lg.valid[0]
    assert not valid[20:].any()  # y <= 0: behind or beside the camera
    assert valid[0, 20, 5]  # straight ahead on the horizon
    f3d = lifter.lift(col, lg)[0, 0]
    assert f3d[0, 20, 5].item() == pytest.approx((w - 1) / 2, abs=1e-5)  # cx at the image centre
    assert (f3d[~valid] == 0).all()


def test_radial_interpolation_of_a_one_hot_distribution():
    bins, max_m = 64, 35.0
    d = bin_centres(bins, max_m)
    b = 20
    probs = torch.zeros(1, bins, 1)
    probs[0, b] = 1.0
    r = torch.linspace(0.0, 50.0, 2001)
    p = interp_bins(probs.expand(1, bins, r.numel()), r, max_m)[0]
    assert r[p.argmax()].item() == pytest.approx(d[b].item(), abs=0.03)
    step = d[1] - d[0]
    assert interp_bins(probs, d[b : b + 1], max_m).item() == pytest.approx(1.0)
    assert interp_bins(probs, d[b : b + 1] + step / 2, max_m).item() == pytest.approx(0.5, abs=1e-5)
    assert (p[(r - d[b]).abs() >= step] == 0).all()
    last = torch.zeros(1, bins, 1)
    last[0, -1] = 1.0
    assert interp_bins(last, torch.tensor([35.0]), max_m).item() == pytest.approx(1.0, abs=1e-5)
    assert interp_bins(last, torch.tensor([35.01]), max_m).item() == 0.0


def test_radial_likelihood_over_the_query_grid():
    grid = BEVGrid()
    lifter = Lifter(grid)
    bins, max_m, b = 64, 35.0, 40
    h, w = 4, 8
    maps = torch.zeros(1, 1 + bins, h, w)
    maps[:, 0] = 0.8  # surface probability
    maps[:, 1 + b] = 1.0
    s = lifter.lift(maps, lifter.grid_for(PANO, (h, w), 1)).reshape(1, 1 + bins, -1)
    r = lifter.radius.reshape(-1)
    ell = radial_likelihood(s[:, 0], s[:, 1:], r, max_m)[0]
    d_b = bin_centres(bins, max_m)[b]
    assert (r[ell.argmax()] - d_b).abs() <= (r - d_b).abs().min() + 1e-6
    assert ell.max().item() <= 0.8 + 1e-6 and ell.max().item() > 0.5
    assert (ell[r > max_m] == 0).all() and (r > max_m).any()


def test_auto_chunks_follow_the_memory_budget(monkeypatch):
    import geosem.models.lifting as lifting

    grid = BEVGrid(n=9, n_z=5)
    feat = torch.randn(2, 3, 4, 8)
    assert Lifter(grid)._chunks(feat) == [(0, 5)]
    monkeypatch.setattr(lifting, "CHUNK_BUDGET", 2 * 3 * 81 * 2)  # two heights per chunk
    auto = Lifter(grid)
    assert auto._chunks(feat) == [(0, 2), (2, 4), (4, 5)]
    lg = auto.grid_for(PANO, (4, 8), 2)
    w = torch.rand(2, 9, 9, 5)
    dense = torch.einsum("bcijk,bijk->bcij", auto.lift(feat, lg), w)
    torch.testing.assert_close(auto.weighted_sum(feat, lg, w), dense)
    with pytest.raises(ValueError, match="lift_chunk"):
        Lifter(grid, chunk=-1)


def test_chunked_checkpointed_sum_equals_dense():
    grid = BEVGrid(n=9, n_z=5)
    feat = torch.randn(2, 3, 4, 8)
    w = torch.rand(2, 9, 9, 5, requires_grad=True)
    dense = Lifter(grid, chunk=5, use_checkpoint=False)
    lg = dense.grid_for(PANO, (4, 8), 2)
    ref = torch.einsum("bcijk,bijk->bcij", dense.lift(feat, lg), w)
    out_d = dense.weighted_sum(feat, lg, w)
    (g_d,) = torch.autograd.grad(out_d.square().sum(), w)
    chunked = Lifter(grid, chunk=2, use_checkpoint=True)
    out_c = chunked.weighted_sum(feat, lg, w)
    (g_c,) = torch.autograd.grad(out_c.square().sum(), w)
    torch.testing.assert_close(out_d, ref)
    torch.testing.assert_close(out_c, out_d)
    torch.testing.assert_close(g_c, g_d)


def _rotated_by_yaw(field: torch.Tensor, grid: BEVGrid, yaw_deg: float) -> torch.Tensor:
    """``field [..., n, n, ...]`` (cells at dims -2, -1 when 4-D: [B, C, n, n]) read at the cells
    of a ground frame turned by ``yaw_deg``: ``new[cell] = old[R(yaw) cell]`` via SE2 / BEVGrid."""
    xy_new = grid.cell_centres_m().reshape(1, -1, 2)
    xy_old = SE2.from_yaw_t(torch.tensor([yaw_deg]), torch.zeros(1, 2)).apply(xy_new)[0]
    rc = grid.metres_to_cell(xy_old).round().long()
    return field[..., rc[:, 0], rc[:, 1]].reshape(field.shape)


@pytest.mark.parametrize("mode", ["radial", "uniform", "learned_softmax"])
def test_pano_roll_equals_rotated_bev(mode):
    """torch.roll(pano, -k) turns the camera by +360 k / W; with W / 4 that is 90 degrees exactly,
    so the BEV fields of the rolled panorama are the old fields read at rotated cells."""
    torch.manual_seed(0)
    model = build_model(tiny_config("pointwise", mode)).eval()
    hg, wg = 16, 32
    k = wg // 4
    yaw = roll_yaw_deg(k, wg)
    assert yaw == 90.0
    pano = torch.rand(1, 3, hg, wg)
    with torch.no_grad():
        a = model.ground_bev(model.encode(pano), PANO)
        b = model.ground_bev(model.encode(torch.roll(pano, -k, dims=-1)), PANO)
    grid = model.grid
    expected = _rotated_by_yaw(a["bev"], grid, yaw)
    # 90 degrees clockwise of the camera = torch.rot90 with k=1 over (row, col)
    torch.testing.assert_close(expected, torch.rot90(a["bev"], 1, dims=(-2, -1)))
    # the camera's own column (x = y = 0) looks straight up / down, where the azimuth (and so the
    # sampled column of the pole row) is undefined: it is the one cell without equivariance
    off = torch.ones(grid.n, grid.n, dtype=torch.bool)
    off[grid.n // 2, grid.n // 2] = False
    torch.testing.assert_close(b["bev"][..., off], expected[..., off], atol=1e-5, rtol=1e-4)
    w_a, w_b = a["weights"].permute(0, 3, 1, 2), b["weights"].permute(0, 3, 1, 2)
    w_exp = _rotated_by_yaw(w_a, grid, yaw)
    torch.testing.assert_close(w_b[..., off], w_exp[..., off], atol=1e-6, rtol=1e-4)
    assert not torch.allclose(a["bev"], b["bev"], atol=1e-3)  # the test is not trivially satisfied
    if mode == "radial":
        shift = k // model.encoder.stride
        torch.testing.assert_close(b["surface_logit"], torch.roll(a["surface_logit"], -shift, dims=-1))
