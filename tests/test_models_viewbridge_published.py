"""ViewBridge as published (``model.backend: viewbridge``, ``model.viewbridge.variant: viewbridge``,
our reconstruction of arXiv 2508.10716): registry, contract, the Surface Model on analytic
inputs, gradients through every loss term, checkpoints, a short training whose loss falls."""

from __future__ import annotations

import math

import pytest
import torch

from geosem.config import load_config
from geosem.geometry import SE2, BEVGrid
from geosem.geometry.visibility import occlusion_depth
from geosem.models.build import build_model
from geosem.models.testing import TINY_SIZES, random_batch, random_targets, tiny_config
from geosem.models.viewbridge import GSViewBridge, SurfaceModel, ViewBridge
from geosem.pose.predict import match_context

pytestmark = pytest.mark.usefixtures("one_thread")

VB = {"model.backend": "viewbridge", "model.viewbridge.variant": "viewbridge",
      "model.lifting": "viewbridge_cross_attention", "loss.geometry": False, "loss.semantic": False,
      "loss.hard_negative": False}
GRID = BEVGrid(n=21, extent=35.5, n_z=11, z_min=-10.0, z_max=10.0)


def _cfg(**extra):
    return tiny_config("cnn_small", "learned_softmax", **{**VB, **extra})


def _model(seed=0, **extra):
    torch.manual_seed(seed)
    return build_model(_cfg(**extra))


def _batch(b=2, seed=0):
    grd_hw, sat_hw = TINY_SIZES["cnn_small"]
    return random_targets(random_batch(b, grd_hw, sat_hw, seed=seed), grd_hw, sat_hw, seed=seed)


def test_variant_selects_the_model_and_bad_choices_name_the_valid_ones():
    assert type(_model()) is ViewBridge
    gs = tiny_config("cnn_small", "radial_vertical", **{"model.backend": "viewbridge"})
    assert type(build_model(gs)) is GSViewBridge  # the default variant: GS-ViewBridge
    with pytest.raises(ValueError, match="viewbridge_cross_attention"):
        build_model(tiny_config("cnn_small", "learned_softmax", **{**VB, "model.lifting": "sample"}))
    with pytest.raises(Exception, match="gs_viewbridge"):
        _cfg(**{"model.viewbridge.variant": "view_bridge"})


def test_contract_keys_and_shapes():
    pred = _model()(_batch())
    n, ng = 9, 81
    for key in ["desc_grd", "desc_sat", "valid_grd", "valid_sat",
                "weights", "height_weights", "dustbin", "match_logits", "dustbin_sat", "dustbin_grd",
                "surface_height", "occlusion_grd", "visibility_grd"]:
        assert key in pred, key
    assert "mass_grd" not in pred  # ViewBridge's pose solvers use P unweighted
    assert "sem_logits_grd" not in pred  # no semantic loss: no semantic head (issue 24)
    assert pred["match_logits"].shape == (2, ng, ng)
    assert pred["visibility_grd"].shape == (2, n, n) and pred["surface_height"].shape == (2, n, n)
    valid = pred["valid_grd"]
    ones = torch.ones(int(valid.sum()))
    assert torch.allclose(pred["weights"].sum(-1)[valid], ones, atol=1e-5)  # v: a softmax over the heights
    assert torch.allclose(pred["desc_grd"].norm(dim=1), torch.ones(2, n, n), atol=1e-4)
    v = pred["visibility_grd"]
    assert ((v >= 0) & (v <= 1)).all()


def test_flat_ground_is_visible_everywhere():
    h = torch.full((1, GRID.n, GRID.n), -2.5)  # the road, 2.5 m below the camera
    d = occlusion_depth(h, GRID, 16)
    far = torch.isfinite(d)
    assert far.sum() > 300 and (d[far] < 0).all()  # every nearer ray point lies below the line of sight
    r = GRID.cell_centres_m().norm(dim=-1)
    assert (~far[0] == (r < 2.5 * GRID.pitch)).all()  # only the cells next to the camera have no occluder


def test_a_wall_hides_the_ground_behind_it_and_not_in_front():
    n, c = GRID.n, GRID.n // 2
    h = torch.full((1, n, n), -2.5)
    h[0, c - 6, :] = 7.5  # a 10 m wall across the grid, 6 rows (10.65 m) north of the camera
    d = occlusion_depth(h, GRID, 32)[0]
    # the ground due north 2-3 rows behind the wall: the line over the wall top runs far above it
    for row in (c - 8, c - 9):
        wall_r, cell_r = 6 * GRID.pitch, (c - row) * GRID.pitch
        expected = 7.5 * cell_r / wall_r + 2.5
        assert 0.85 * expected < d[row, c] <= expected + 1e-4  # discrete bilinear reads of a 1-cell wall
    assert (d[c - 5 : c, c] < 0).all() or not torch.isfinite(d[c - 5 : c, c]).all()  # in front: visible
    assert d[c + 4, c] < 0  # south, away from the wall: visible
    assert d[c - 6, c] < 0  # the wall top itself is seen


def test_surface_model_height_is_the_expected_query_height_and_gates_visibility():
    sm = SurfaceModel(GRID, 16, margin_m=0.5, temperature_m=0.25)
    n, n_z = GRID.n, GRID.n_z
    v = torch.zeros(1, n, n, n_z)
    v[..., 3] = 1.0  # z_3 = -4 m everywhere: flat ground
    v[0, 4, :, 3], v[0, 4, :, 9] = 0.5, 0.5  # row 4: half -4 m, half +8 m -> expected height 2 m
    valid = torch.ones(1, n, n, dtype=torch.bool)
    valid[0, -1, -1] = False
    out = sm(v, valid)
    z = GRID.heights()
    assert out["surface_height"][0, 0, 0] == pytest.approx(float(z[3]))
    assert out["surface_height"][0, 4, 0] == pytest.approx(0.5 * float(z[3] + z[9]))
    vis = out["visibility_grd"][0]
    assert vis[-1, -1] == 0  # an invalid column is not visible
    assert out["surface_height"][0, -1, -1] == GRID.z_min  # ... and hides nothing (the lowest height)
    expected = torch.sigmoid((0.5 - out["occlusion_grd"][0]) / 0.25)
    assert torch.allclose(vis[:-1], expected[:-1])
    assert (vis[n // 2 + 1 :, :-1] > 0.9).all()  # flat ground south of the camera: visible
    assert (vis[:3, 7:14] < 0.01).all()  # the ground 2+ rows behind the 2 m high row 4: hidden


def test_visibility_gates_the_ground_features():
    model = _model().eval()
    batch = _batch()
    with torch.no_grad():
        pred = model(batch)
        vis = pred["visibility_grd"]
        captured = {}

        def hook(_, args, kwargs):
            captured["gate"] = kwargs.get("gate")

        h = model.ground.register_forward_pre_hook(hook, with_kwargs=True)
        model(batch)
        h.remove()
    assert torch.equal(captured["gate"], vis)


def test_pose_uses_the_unweighted_matching_probabilities():
    model = _model()
    batch = _batch()
    pred = {k: v.detach() for k, v in model(batch).items()}
    ctx = match_context(pred, batch, model.cfg)
    assert ctx.mass_grd is None and torch.equal(ctx.P_pose, ctx.P)
    assert torch.equal(ctx.logits, pred["match_logits"])  # InfoNCE reads the refined logits


@pytest.mark.parametrize("term", ["vce", "infonce"])
def test_each_loss_term_reaches_lifting_surface_and_back_end(term):
    model = _model().train()
    batch = _batch()
    pred = model(batch)
    pred["visibility_grd"].retain_grad()
    out = model.loss(pred, batch)
    assert torch.isfinite(out[term]) and out[term] > 0
    out[term].backward()
    assert pred["visibility_grd"].grad.abs().sum() > 0  # through the Surface Model's gate
    grads = dict(model.named_parameters())
    names = ["lifting.queries", "lifting.blocks.0.cross_attn.height.weight", "ground.inp.weight",
             "refiner.gamma", "sat.proj."]
    names += ["dustbin_head.mlp.0.weight"] if term == "vce" else []  # InfoNCE reads the logits only
    for name in names:
        ps = [p for k, p in grads.items() if k.startswith(name)]
        assert ps and any(p.grad is not None and p.grad.abs().sum() > 0 for p in ps), (term, name)


def test_gradients_reach_every_trainable_tensor_but_the_unused_semantic_head():
    model = _model().train()
    batch = _batch()
    out = model.loss(model(batch), batch)
    assert set(k for k in ("geom", "semantic", "hn") if float(out.get(k, 0.0)) != 0.0) == set()
    out["total"].backward()
    dead = [n for n, p in model.named_parameters()
            if p.requires_grad and (p.grad is None or not p.grad.any()) and not n.startswith("semantic.")]
    assert not dead


def test_vertical_height_supervises_the_learned_height_softmax():
    """loss.vertical_height: GeoSem's satellite height loss, alone, on ViewBridge's learned height
    softmax v (pred['height_weights']); it reaches the cross-attention's height projection."""
    from geosem.losses.objective import height_term, required_targets

    model = _model(**{"loss.vertical_height": True}).train()
    cfg = model.cfg
    assert required_targets(cfg) == {"sat_height"}
    batch = _batch()
    pred = model(batch)
    out = model.loss(pred, batch)
    assert "geom" not in out and "radial_dist" not in out and torch.isfinite(out["height"])
    ctx = match_context({k: v.detach() for k, v in pred.items()}, batch, cfg)
    T_gt = SE2.from_yaw_t(batch["gt_yaw_deg"], batch["gt_xy_m"])
    manual = height_term({"height_weights": pred["height_weights"]}, batch, ctx, T_gt, cfg)
    torch.testing.assert_close(out["height"], manual)
    torch.testing.assert_close(out["total"], out["base"] + cfg.loss.lambda_v * out["height"])
    out["height"].backward()
    last = f"lifting.blocks.{cfg.model.fg2_blocks - 1}.cross_attn.height.weight"
    assert dict(model.named_parameters())[last].grad.abs().sum() > 0
    off = _model().loss(_model()(batch), batch)
    assert "height" not in off  # default off: the term is absent


def test_vertical_height_and_geometry_together_are_refused():
    model = _model(**{"loss.vertical_height": True, "loss.geometry": True})
    batch = _batch()
    with pytest.raises(ValueError, match="set only one of them"):
        model.loss(model(batch), batch)


def test_paper_size_viewbridge_has_fg2s_six_blocks():
    """FG^2's six 1024-wide cross-attention blocks at paper size: the count grows by exactly five
    blocks of FG^2's architecture over a one-block build (test_models_fg2arch._block_count)."""
    from test_models_fg2arch import _block_count

    over = ["model.encoder.name=pointwise", "model.encoder.channels=1024", "model.encoder.trainable=false"]
    counts = {}
    for blocks in (6, 1):
        cfg = load_config("vigor_cross_unknown_viewbridge", over + [f"model.fg2_blocks={blocks}"])
        model = build_model(cfg)
        counts[blocks] = sum(p.numel() for k, p in model.named_parameters() if not k.startswith("encoder."))
        del model
    m = load_config("vigor_cross_unknown_viewbridge").model
    assert m.fg2_blocks == 6
    per_block = _block_count(1024, m.fg2_heads, m.fg2_points, int(1024 * m.fg2_ffn_ratio))
    assert counts[6] - counts[1] == 5 * per_block
    assert 100e6 < counts[6] < 105e6, counts[6]  # 102.87 M (docs/model.md "ViewBridge")


def test_checkpoint_roundtrip_reproduces_outputs():
    a, b = _model(seed=0).eval(), _model(seed=1).eval()
    b.load_trainable_state_dict(a.trainable_state_dict())
    batch = _batch()
    with torch.no_grad():
        pa, pb = a(batch), b(batch)
    assert torch.allclose(pa["match_logits"], pb["match_logits"])
    assert torch.allclose(pa["visibility_grd"], pb["visibility_grd"])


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
    assert all(math.isfinite(x) for x in losses)
    assert sum(losses[-5:]) / 5 < 0.8 * sum(losses[:5]) / 5, losses


@pytest.mark.parametrize("name", ["vigor_cross_unknown_viewbridge", "vigor_same_unknown_viewbridge",
                                  "dressd_cross_unknown_viewbridge", "dressd_same_unknown_viewbridge",
                                  "kitti_pm10_viewbridge", "synth_viewbridge"])
def test_viewbridge_configs(name):
    cfg = load_config(name)
    m = cfg.model
    assert (m.backend, m.viewbridge.variant, m.lifting, m.height_mode) == (
        "viewbridge", "viewbridge", "viewbridge_cross_attention", "learned_softmax")
    assert not (cfg.loss.geometry or cfg.loss.semantic or cfg.loss.hard_negative)
    assert cfg.loss.vertical_height and cfg.loss.lambda_v == 1.0  # ViewBridge's height consistency
    assert m.fg2_blocks == (1 if name == "synth_viewbridge" else 6)  # FG^2's six at paper size
    if name != "synth_viewbridge":
        assert (m.grid.n, m.grid.n_z, m.num_correspondences, m.descriptor_dim) == (41, 11, 1024, 128)
        assert cfg.loss.beta == (1.0 if name.startswith("kitti") else 100.0)
        assert m.encoder.name == "dinov2" and not m.encoder.trainable
