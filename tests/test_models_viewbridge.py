"""GS-ViewBridge (``model.backend: viewbridge``, paper App. B.6.2): contract, w = v * ell without
renormalisation, mass gating, adaptive dustbin, mass-weighted sampling, gradients, training."""

from __future__ import annotations

import pytest
import torch

from geosem.config import load_config
from geosem.losses.objective import objective
from geosem.matching import dual_softmax
from geosem.models.build import build_model
from geosem.models.planar import GroundBranch
from geosem.models.testing import TINY_SIZES, random_batch, random_targets, tiny_config
from geosem.pose.predict import match_context, sampled_procrustes

pytestmark = pytest.mark.usefixtures("one_thread")

GS = {"model.backend": "viewbridge", "loss.geometry": True, "loss.semantic": True, "loss.hard_negative": True}
VB_KEYS = ["match_logits", "dustbin_sat", "dustbin_grd", "mass_grd", "height_weights", "likelihood"]


def _cfg(**extra):
    return tiny_config("cnn_small", "radial_vertical", **{**GS, **extra})


def _model(seed=0, **extra):
    torch.manual_seed(seed)
    return build_model(_cfg(**extra))


def _batch(b=2, seed=0):
    grd_hw, sat_hw = TINY_SIZES["cnn_small"]
    return random_targets(random_batch(b, grd_hw, sat_hw, seed=seed), grd_hw, sat_hw, seed=seed)


def test_contract_keys_and_shapes():
    pred = _model()(_batch())
    for key in ["desc_grd", "desc_sat", "valid_grd", "valid_sat", "sem_logits_grd", "sem_logits_sat",
                "weights", "dustbin", "surface_logit", "radial_logits", "depth_mean", "depth_std"] + VB_KEYS:
        assert key in pred, key
    n, ng = 9, 81
    assert pred["match_logits"].shape == (2, ng, ng)
    assert pred["dustbin_sat"].shape == (2, ng) and pred["dustbin_grd"].shape == (2, ng)
    assert pred["mass_grd"].shape == (2, n, n) and pred["height_weights"].shape == (2, n, n, 3)
    assert torch.allclose(pred["desc_grd"].norm(dim=1), torch.ones(2, n, n), atol=1e-4)


def test_weights_are_v_times_ell_not_renormalised():
    pred = _model()(_batch())
    v, ell, w = pred["height_weights"], pred["likelihood"], pred["weights"]
    valid = pred["valid_grd"]
    ones = torch.ones(int(valid.sum()))
    assert torch.allclose(v.sum(-1)[valid], ones, atol=1e-5)  # v: softmax over the heights
    assert torch.equal(w, v * ell)
    assert torch.allclose(pred["mass_grd"], w.sum(-1))
    assert (pred["mass_grd"][valid] < 1 - 1e-3).any()  # not renormalised: ell < 1 leaves mass below 1


def test_backend_needs_its_height_mode():
    with pytest.raises(ValueError, match="radial_vertical"):
        build_model(tiny_config("cnn_small", "radial", **GS))


def test_mass_gates_before_and_after_the_planar_blocks():
    torch.manual_seed(0)
    proj = torch.nn.Conv2d(8, 4, 1)  # per-cell projection: a cell's output depends on its own input only
    branch = GroundBranch(6, 3, 8, 1, 2, 2.0, proj).eval()
    bev = torch.randn(1, 6, 3, 3)
    ones = torch.ones(1, 3, 3)
    assert torch.allclose(branch(bev, gate=ones), branch(bev))  # unit mass: no change
    gate = ones.clone()
    gate[0, 1, 1] = 0.0
    out = branch(bev, gate=gate)
    # after the blocks: the zero-mass cell reads exactly proj(0), whatever the features elsewhere
    assert torch.allclose(out[0, :, 1, 1], proj.bias, atol=1e-6)
    # before the blocks: the zero-mass cell's own features do not reach the other cells
    bev2 = bev.clone()
    bev2[0, :, 1, 1] += 5.0
    assert torch.allclose(branch(bev2, gate=gate), out, atol=1e-6)
    assert not torch.allclose(branch(bev2), branch(bev), atol=1e-3)  # ungated: it does


def test_adaptive_dustbin_matches_scalar_when_constant_and_acts_per_row():
    gen = torch.Generator().manual_seed(0)
    logits = torch.randn(1, 5, 4, generator=gen)
    vs, vg = torch.ones(1, 5, dtype=torch.bool), torch.ones(1, 4, dtype=torch.bool)
    db = torch.tensor(0.7)
    P = dual_softmax(logits, vs, vg, db)
    same = dual_softmax(logits, vs, vg, db, torch.full((1, 5), 0.7), torch.full((1, 4), 0.7))
    assert torch.allclose(P, same)
    high = torch.full((1, 5), 0.7)
    high[0, 2] = 20.0  # satellite row 2 prefers its dustbin
    Ph = dual_softmax(logits, vs, vg, db, high, torch.full((1, 4), 0.7))
    assert Ph[0, 2].sum() < 1e-6 and torch.allclose(Ph[0, :2], P[0, :2], atol=1e-2)


def test_ground_mass_weights_sampling_and_alignment():
    model = _model()
    batch = _batch()
    pred = {k: v.detach() for k, v in model(batch).items()}
    mass = torch.ones_like(pred["mass_grd"])
    mass[:, :4] = 0.0  # the first four rows of ground cells carry no mass
    pred["mass_grd"] = mass
    ctx = match_context(pred, batch, model.cfg)
    assert torch.allclose(ctx.P_pose, ctx.P * mass.reshape(2, 1, -1))
    _, _, _, idx_g, w = sampled_procrustes(ctx, 64, torch.Generator().manual_seed(0))
    assert (w[idx_g < 4 * 9] == 0).all() and (w > 0).any()


def test_height_loss_reads_v():
    model = _model()
    batch = _batch()
    pred = model(batch)
    gen = torch.Generator().manual_seed(0)
    h = objective(pred, batch, model.cfg, gen)["height"]

    def height(p):
        return objective(p, batch, model.cfg, torch.Generator().manual_seed(0))["height"]

    assert torch.allclose(height(dict(pred, weights=torch.rand_like(pred["weights"]))), h)  # w changes
    assert not torch.allclose(height(dict(pred, height_weights=torch.rand_like(pred["weights"]))), h)  # v


def test_refined_logits_feed_infonce_and_hard_negatives():
    model = _model()
    batch = _batch()
    pred = model(batch)
    ctx = match_context(pred, batch, model.cfg)
    assert torch.equal(ctx.logits, pred["match_logits"])
    assert model.refiner.gamma.item() == pytest.approx(model.cfg.model.refiner_scale)


def test_gradients_reach_every_trainable_tensor():
    model = _model().train()
    batch = _batch()
    out = model.loss(model(batch), batch)
    for term in ("vce", "infonce", "height", "semantic"):
        assert torch.isfinite(out[term]) and out[term] > 0, term
    out["total"].backward()
    params = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    dead = [n for n, p in params if p.grad is None or not p.grad.any()]
    assert not dead


def test_loss_weights_follow_the_paper():  # the shared paper settings: tests/test_paper_configs.py
    for name in ("vigor_cross_unknown_gs_viewbridge", "vigor_same_unknown_gs_viewbridge"):
        cfg = load_config(name)
        assert (cfg.model.backend, cfg.model.height_mode) == ("viewbridge", "radial_vertical")
        assert (cfg.loss.lambda_g, cfg.loss.lambda_s, cfg.loss.lambda_h) == (1.0, 1.0, 1.0)
        assert (cfg.loss.hn_radius_cells, cfg.loss.hn_topk, cfg.loss.hn_min_confidence) == (1, 32, 0.5)
        assert (cfg.model.grid.n, cfg.model.grid.n_z, cfg.model.num_correspondences) == (41, 11, 1024)
        assert cfg.model.semantic_hidden == 64 and cfg.model.descriptor_dim == 128
    assert load_config("synth_gs_viewbridge").model.backend == "viewbridge"


def test_checkpoint_roundtrip_reproduces_outputs():
    a, b = _model(seed=0).eval(), _model(seed=1).eval()
    b.load_trainable_state_dict(a.trainable_state_dict())
    batch = _batch()
    with torch.no_grad():
        assert torch.allclose(a(batch)["match_logits"], b(batch)["match_logits"])


def test_short_training_lowers_the_loss():
    model = _model().train()
    batch = _batch(b=2, seed=3)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(25):
        out = model.loss(model(batch), dict(batch, _draw_seed=torch.tensor([5, 6])))
        opt.zero_grad()
        out["total"].backward()
        opt.step()
        losses.append(float(out["total"].detach()))
    assert sum(losses[-5:]) / 5 < 0.8 * sum(losses[:5]) / 5, losses


def _paper_trainable(name):
    over = ["model.encoder.name=pointwise", "model.encoder.channels=1024", "model.encoder.trainable=false"]
    model = build_model(load_config(name, over))
    return model, sum(p.numel() for k, p in model.named_parameters() if not k.startswith("encoder."))


def test_paper_size_adds_only_the_viewbridge_heads_to_gs_fg2():
    """Paper size: GS-ViewBridge = GS-FG^2 + vertical head + SimRefiner + adaptive dustbin."""
    vb, n_vb = _paper_trainable("vigor_cross_unknown_gs_viewbridge")
    _, n_fg2 = _paper_trainable("vigor_cross_unknown_gs_fg2")
    m = vb.cfg.model
    c, hv, nz, h = 1024, m.vertical_hidden, m.grid.n_z, m.refiner_hidden
    d, hd = m.descriptor_dim, m.dustbin_hidden
    vertical = 2 * c + (c * hv + hv) + nz * hv + hv  # LN, Linear(C, hv), height embedding, Linear(hv, 1)
    refiner = (9 * h + h) + (9 * h + 1) + 2 * ((2 * h + h) + (h + 1)) + 1  # convs, row / col MLPs, gamma
    dustbin = (d * hd + hd) + (hd + 1)
    assert n_vb - n_fg2 == vertical + refiner + dustbin
