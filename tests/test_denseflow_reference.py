"""DenseFlow as its public code (zexianghui/DenseFlow_localization, issue 25): convex 8x upsampling
with full-resolution losses and pose fit, the per-tile BEV extent, the c^2-weighted least squares,
the projected loss cells, DenseFlow's protocol (AdamW / OneCycle / restart at the pose phase, exact
resume across it), the paper-size parameter count against the reference's layer shapes, and the
CPU-sized DenseFlow / GS-DenseFlow configs training two steps."""

from __future__ import annotations

import json
import math

import pytest
import torch
import torch.nn.functional as F

from geosem.config import CONFIG_DIR, load_config
from geosem.geometry import SE2, BEVGrid
from geosem.geometry.canvas import SatelliteCanvas
from geosem.models.build import build_model
from geosem.models.denseflow import convex_upsample, gt_flow, upsample_cells
from geosem.models.lifting import Lifter
from geosem.models.testing import random_batch, random_targets
from geosem.pose.procrustes import weighted_procrustes
from tests.resume_helpers import assert_same_state, final_state

pytestmark = pytest.mark.usefixtures("one_thread")

GRD, SAT = (32, 64), (32, 32)
TINY = {
    "model.backend": "denseflow", "model.grid.n": 8, "model.denseflow.init": "random",
    "model.denseflow.widths": "[8,8,16,16]", "model.denseflow.feat_dim": 16,
    "model.denseflow.hidden_dim": 16, "model.denseflow.context_dim": 8,
    "model.denseflow.corr_levels": 2, "model.denseflow.corr_radius": 2, "model.denseflow.iters": 2,
    "model.denseflow.refine_blocks": 1, "model.denseflow.upsample": 4, "train.mixed_precision": "no",
}


def _cfg(**extra):
    return load_config(overrides=[f"{k}={v}" for k, v in {**TINY, **extra}.items()])


def _batch(b=2, seed=0, mpp=None):
    batch = random_targets(random_batch(b, GRD, SAT, seed=seed), GRD, SAT, seed=seed)
    batch["sat_mpp"] = torch.full((b,), 8.0 / SAT[0]) if mpp is None else torch.as_tensor(mpp)
    return batch


# ------------------------------------------------------------------ convex upsampling
def test_convex_upsampling_is_rafts():
    """RAFT's ``upsample_flow``: fine pixel ``(f i + a, f j + b)`` = softmax over the 9 mask logits
    of channel block ``(k, a, b)`` times ``f x`` the 3 x 3 zero-padded neighbours; a mask peaked on
    the centre neighbour is nearest upsampling, a flat one the 3 x 3 mean (written out)."""
    torch.manual_seed(0)
    f, flow = 2, torch.randn(2, 2, 3, 4)
    peaked = torch.full((2, 9, f, f, 3, 4), -1e4)
    peaked[:, 4] = 0.0
    up = convex_upsample(flow, peaked.reshape(2, 9 * f * f, 3, 4), f)
    assert torch.allclose(up, f * flow.repeat_interleave(f, -2).repeat_interleave(f, -1))
    flat = convex_upsample(flow, torch.zeros(2, 9 * f * f, 3, 4), f)
    mean = f * F.avg_pool2d(flow, 3, 1, 1, count_include_pad=True)
    assert torch.allclose(flat, mean.repeat_interleave(f, -2).repeat_interleave(f, -1), atol=1e-6)
    # one fine pixel against the definition, random mask
    mask = torch.randn(2, 9 * f * f, 3, 4)
    up = convex_upsample(flow, mask, f)
    i, j, a, b = 1, 2, 1, 0
    w = torch.softmax(mask.view(2, 9, f, f, 3, 4)[:, :, a, b, i, j], dim=1)  # [B, 9]
    pad = F.pad(f * flow, (1, 1, 1, 1))
    nb = torch.stack([pad[:, :, i + di, j + dj] for di in range(3) for dj in range(3)], -1)  # [B, 2, 9]
    assert torch.allclose(up[:, :, f * i + a, f * j + b], (nb * w[:, None]).sum(-1), atol=1e-6)


def test_upsampled_flow_feeds_the_losses_and_the_pose():
    """With ``upsample`` 4 the model returns ``flows_up [K, B, 2, 4n, 4n]``; a planted exact fine flow
    gives zero flow loss and the ground-truth pose, whatever the coarse flow says."""
    model = build_model(_cfg())
    batch = _batch(b=2, seed=1)
    batch["gt_yaw_deg"] = torch.tensor([25.0, -140.0])
    batch["gt_xy_m"] = torch.tensor([[0.4, -0.3], [-0.2, 0.5]])
    pred = model(batch)
    assert pred["flows_up"].shape == (2, 2, 2, 32, 32) and pred["flows"].shape == (2, 2, 2, 8, 8)
    xy_fine = model.ground_cells_m(batch, 32, 2, torch.device("cpu"))
    target, _ = gt_flow(batch, model.grid, 32, torch.device("cpu"), xy_fine)
    planted = {**pred, "flows_up": target[None].repeat(2, 1, 1, 1, 1),
               "flows": pred["flows"] + 5.0, "conf_logit": torch.full_like(pred["conf_logit"], 6.0)}
    planted["valid_grd"] = torch.ones_like(pred["valid_grd"])
    terms = model.loss(planted, batch)
    assert float(terms["flow"]) < 1e-4
    T, ok = model.predict_pose(planted, batch, ransac=False)
    T_gt = SE2.from_yaw_t(batch["gt_yaw_deg"], batch["gt_xy_m"])
    assert ok.all() and torch.allclose(T.t, T_gt.t, atol=1e-3) and torch.allclose(T.R, T_gt.R, atol=1e-4)


def test_fine_mask_and_confidence_are_denseflows_bilinear_upsampling():
    """The loss mask is the projection mask upsampled bilinearly (align_corners) and thresholded > 0
    (any overlap counts, as ``F.interpolate(mask).bool()``); the confidence is upsampled the same way
    (``upConf``) after masking."""
    valid = torch.zeros(1, 1, 4, 4)
    valid[..., 1, 1] = 1.0
    up = upsample_cells(valid, 16)
    assert up.shape == (1, 1, 16, 16)
    on = up[0, 0] > 0
    rows, cols = torch.nonzero(on, as_tuple=True)
    # align_corners=True: fine index p sits at coarse 3 p / 15; overlap with coarse 1 is (0, 2) open
    assert rows.min() == 1 and rows.max() == 9 and cols.min() == 1 and cols.max() == 9
    assert upsample_cells(valid, 4) is valid


# ------------------------------------------------------------------ per-tile extent
def test_bev_extent_follows_each_tiles_metres_per_pixel():
    """``extent: tile``: the ground cells are the tile's cells (per-sample metres per pixel: NewYork
    and Seattle at 512 px); the lifting projects the queries scaled to that extent, exactly what a
    grid built at the tile's extent samples; an identity pose has zero flow in every city."""
    mpp = torch.tensor([0.113248 * 640 / 512, 0.100817 * 640 / 512]) * 512 / SAT[0]
    model = build_model(_cfg())
    batch = _batch(mpp=mpp)
    pred = model(batch)
    n = model.grid.n
    for b in range(2):
        canvas = SatelliteCanvas(SAT[0], SAT[1], float(mpp[b]))
        assert torch.allclose(pred["xy_grd"][b], canvas.cell_centres_m(n).reshape(-1, 2), atol=1e-5)
        e = SAT[1] * float(mpp[b]) * (n - 1) / (2 * n)  # the outer cell centres
        ref = Lifter(BEVGrid(n, e, 1, -2.0, -2.0))
        feat_hw = (4, 8)
        want = ref.grid_for(batch, feat_hw, 1)
        got = model.lifter.grid_for(batch, feat_hw, 2, model.xy_scale(batch))
        assert torch.allclose(got.grid[b], want.grid[0], atol=1e-5)
        assert torch.equal(got.valid[b], want.valid[0])
    batch["gt_yaw_deg"], batch["gt_xy_m"] = torch.zeros(2), torch.zeros(2, 2)
    xy = model.ground_cells_m(batch, n, 2, torch.device("cpu"))
    flow, on_tile = gt_flow(batch, model.grid, n, torch.device("cpu"), xy)
    assert torch.allclose(flow, torch.zeros_like(flow), atol=1e-4) and on_tile.all()
    # model.grid's fixed metres (extent: grid) do not land on the tile's cells of either city
    fixed = build_model(_cfg(**{"model.denseflow.extent": "grid", "model.grid.extent": 4.0}))
    xy = fixed.ground_cells_m(batch, n, 2, torch.device("cpu"))
    flow, _ = gt_flow(batch, fixed.grid, n, torch.device("cpu"), xy)
    assert flow.abs().amax() > 0.5
    # GS-DenseFlow's terms live on the metric grid: a per-tile grid is refused, with the fix named
    with pytest.raises(ValueError, match="extent=grid"):
        build_model(_cfg(**{"model.denseflow.geosem": "true"}))


def test_fine_cells_of_the_metric_grid_subdivide_its_cells():
    """``extent: grid`` with upsampling: each ``model.grid`` cell splits into ``f x f`` fine cells whose
    mean is the cell centre."""
    model = build_model(_cfg(**{"model.denseflow.extent": "grid", "model.grid.extent": 3.5}))
    fine = model.ground_cells_m(_batch(), 32, 1, torch.device("cpu")).reshape(8, 4, 8, 4, 2)
    coarse = model.grid.cell_centres_m()
    assert torch.allclose(fine.mean(dim=(1, 3)), coarse, atol=1e-5)
    assert torch.allclose(fine[0, 1, 0, 0] - fine[0, 0, 0, 0], torch.tensor([0.0, -1.0 / 4]), atol=1e-5)


# ------------------------------------------------------------------ c^2 least squares
def _denseflow_least_squares(a: torch.Tensor, b: torch.Tensor, w: torch.Tensor):
    """DenseFlow's ``Least_Squares_weight`` written out (facts of models_vigor.py): centroids
    weighted by ``w``, both centred sets multiplied by ``w``, ``H = A'^T B' + 1e-5 I``, SVD,
    ``R = V U^T``, ``t = G_B - R G_A``."""
    ws = w.sum(1, keepdim=True) + 1e-6
    ga, gb = (a * w[..., None]).sum(1) / ws, (b * w[..., None]).sum(1) / ws
    am, bm = (a - ga[:, None]) * w[..., None], (b - gb[:, None]) * w[..., None]
    H = am.transpose(1, 2) @ bm + 1e-5 * torch.eye(2, dtype=a.dtype)
    U, _, V = torch.svd(H)
    R = V @ U.transpose(1, 2)
    return R, gb - (R @ ga[..., None])[..., 0]


def test_c2_least_squares_is_denseflows():
    torch.manual_seed(0)
    g = torch.randn(3, 200, 2, dtype=torch.float64) * 10
    T = SE2.from_yaw_t(torch.tensor([30.0, -120.0, 175.0]),
                       torch.tensor([[1.0, -2.0], [0.5, 3.0], [-4.0, 0.0]]))
    s = T.apply(g.float()).double() + torch.randn(3, 200, 2, dtype=torch.float64) * 1.5
    c = torch.rand(3, 200, dtype=torch.float64)
    R_ref, t_ref = _denseflow_least_squares(g, s, c)
    T2, ok = weighted_procrustes(g, s, c, cov=c * c)
    assert ok.all()
    assert torch.allclose(T2.R.double(), R_ref, atol=1e-4) and torch.allclose(T2.t.double(), t_ref, atol=1e-3)
    T1, _ = weighted_procrustes(g, s, c)  # c both times: another estimate under this noise
    assert (T1.R - T2.R).abs().amax() > 1e-4
    # the model's pose weighting switch
    model, plain = build_model(_cfg()), build_model(_cfg(**{"model.denseflow.pose_weighting": "c"}))
    batch = _batch(seed=2)
    pred = model(batch)
    pred["conf_logit"] = torch.randn_like(pred["conf_logit"]) * 3
    A, _ = model.solve(pred, batch)
    B, _ = plain.solve(pred, batch)
    assert not torch.allclose(A.t, B.t)


# ------------------------------------------------------------------ loss cells
def test_flow_and_confidence_losses_cover_projected_cells_off_the_tile_too():
    """DenseFlow's ``sequence_loss`` reads every pixel of the projection mask, wherever its target
    lands (``match`` has no on-tile test): an error only on the cells whose target leaves the tile
    counts with ``loss_cells: projected`` and not with ``on_tile``; the pose weights every projected
    cell either way."""
    cfg_over = {"model.denseflow.upsample": 1}
    model = build_model(_cfg(**cfg_over))
    on_tile_model = build_model(_cfg(**cfg_over, **{"model.denseflow.loss_cells": "on_tile"}))
    batch = _batch(b=1, seed=3)
    batch["gt_yaw_deg"], batch["gt_xy_m"] = torch.tensor([0.0]), torch.tensor([[2.5, 0.0]])  # 2.5 cells east
    xy = model.ground_cells_m(batch, 8, 1, torch.device("cpu"))
    target, on_tile = gt_flow(batch, model.grid, 8, torch.device("cpu"), xy)
    assert (~on_tile).any() and on_tile.any()
    flows = target.clone()
    flows[:, :, ~on_tile[0]] += 3.0  # wrong only where the target is off the tile
    pred = {"flows": flows[None], "conf_logit": torch.zeros(1, 1, 8, 8),
            "valid_grd": torch.ones(1, 8, 8, dtype=torch.bool),
            "valid_sat": torch.ones(1, 8, 8, dtype=torch.bool)}
    assert float(model.loss(pred, batch)["flow"]) > 1.0
    assert float(on_tile_model.loss(pred, batch)["flow"]) < 1e-4


# ------------------------------------------------------------------ the paper-size build
def _reference_parameter_count() -> int:
    """DenseFlow's VIGOR model from its layer shapes (gen_BEV/ResNet.py, gen_BEV/VGG.py RefineNet,
    op_flow/update.py BasicUpdateBlock; conv weights + biases, BatchNorm weight + bias; InstanceNorm
    without affine), without the unused ``damping`` parameter (3)."""
    def conv(i, o, k, bias=True):
        return i * o * k + (o if bias else 0)

    def block(i, o):  # torchvision BasicBlock, bias-free convs
        down = conv(i, o, 1, False) + 2 * o if i != o else 0
        return conv(i, o, 9, False) + 2 * o + conv(o, o, 9, False) + 2 * o + down

    resnet = conv(3, 64, 49, False) + 128 + 2 * block(64, 64) + block(64, 128) + block(128, 128) \
        + block(128, 256) + block(256, 256)  # layer3: DenseFlow's _make_layer(128, 256, 2)
    refine = conv(256, 256, 49) + 6 * 2 * conv(256, 256, 9) + conv(256, 256, 1)  # fnet1 / cnet1
    encoder = conv(4 * 81, 256, 1) + conv(256, 192, 9) + conv(2, 128, 49) + conv(128, 64, 9) \
        + conv(256, 126, 9)
    gru = 6 * conv(128 + 256, 128, 5)
    heads = conv(128, 256, 9) + conv(256, 2, 9)  # FlowHead
    heads += conv(128, 256, 9) + conv(256, 64, 9) + conv(64, 1, 9) + conv(1, 1, 1)  # FlowConfidence
    mask = conv(128, 256, 9) + conv(256, 64 * 9, 1)  # the convex-upsampling mask
    assert mask == 443_200
    return 2 * resnet + 2 * refine + encoder + gru + heads + mask


def test_paper_denseflow_builds_with_the_references_parameter_count(tmp_path):
    """The paper DenseFlow config at its size: the reference's 29,846,339 parameters (443,200 of
    them the upsampling mask), loaded from a torchvision-named ResNet18 file."""
    from geosem.models.denseflow import ResNetFeatures

    assert _reference_parameter_count() == 29_846_339
    path = tmp_path / "resnet18-f37072fd.pth"
    torch.save(ResNetFeatures([64, 64, 128, 256], 2).state_dict(), path)
    cfg = load_config(CONFIG_DIR / "vigor_cross_unknown_denseflow.yaml",
                      [f"model.denseflow.weights_path={path}"])
    model = build_model(cfg)
    # the reference's conv biases right before an instance norm cancel exactly (identically zero
    # gradient, issue 24) and are not built: count them back to compare with the reference
    cancelled = sum(m.out_channels for m in model.modules() if getattr(m, "cancelled_bias", None))
    assert cancelled == 6_656
    assert sum(p.numel() for p in model.parameters()) + cancelled == 29_846_339
    assert sum(p.numel() for p in model.update.mask_head.parameters()) == 443_200
    gs = build_model(load_config(CONFIG_DIR / "vigor_cross_unknown_gs_denseflow.yaml",
                                 [f"model.denseflow.weights_path={path}"]))
    heads = sum(p.numel() for m in (gs.radial, gs.vertical, gs.semantic) for p in m.parameters())
    assert sum(p.numel() for p in gs.parameters()) + cancelled == 29_846_339 + heads == 30_070_599


@pytest.mark.parametrize("name", ["vigor_cross_unknown_denseflow", "vigor_same_unknown_gs_denseflow"])
def test_paper_configs_refuse_to_train_without_imagenet_weights(name):
    cfg = load_config(CONFIG_DIR / f"{name}.yaml")
    assert cfg.model.denseflow.init == "imagenet" and cfg.model.denseflow.weights_path == ""
    with pytest.raises(ValueError, match=r"weights_path.*resnet18-f37072fd\.pth"):
        build_model(cfg)


# ------------------------------------------------------------------ DenseFlow's protocol
def test_denseflow_protocol_optimiser_and_schedule():
    """AdamW(2e-5, wd 5e-5, eps 1e-8) and, per phase, a linear OneCycle: lr/25 at the first step, the
    peak after 5 % of the phase, decaying linearly; the restart falls on the pose phase's first
    step (epoch 25 of 40)."""
    from geosem.train.build import build_optimizer, build_scheduler, restart_step

    cfg = _cfg(**{"train.protocol": "denseflow", "train.lr": 2e-5, "train.weight_decay": 5e-5})
    assert restart_step(cfg, 40) == 25 and restart_step(cfg, 4000) == 2500
    assert restart_step(_cfg(**{"model.denseflow.pose_start": 0.0}), 10) == 0
    assert restart_step(_cfg(**{"model.denseflow.pose_start": 1.0}), 10) == 10
    p = torch.nn.Parameter(torch.zeros(1))
    opt = build_optimizer(cfg, torch.nn.Linear(1, 1))
    assert type(opt) is torch.optim.AdamW
    assert opt.defaults["eps"] == 1e-8 and opt.defaults["weight_decay"] == 5e-5
    opt = torch.optim.AdamW([p], lr=2e-5)
    sched = build_scheduler(cfg, opt, 400, phase=0)  # phase 0: 250 steps
    lrs = []
    for _ in range(250):
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    assert math.isclose(lrs[0], 2e-5 / 25, rel_tol=1e-6)
    peak = max(range(250), key=lambda i: lrs[i])
    assert abs(peak - 0.05 * 250) <= 1.5 and math.isclose(lrs[peak], 2e-5, rel_tol=1e-2)
    down = [lrs[i] - lrs[i + 1] for i in range(peak + 1, 248)]
    assert min(down) > 0 and max(down) - min(down) < 1e-3 * max(down)  # linear
    assert lrs[-1] < 2e-5 * 0.01
    with pytest.raises(ValueError, match="onecycle_steps"):
        build_scheduler(_cfg(**{"train.protocol": "denseflow", "train.onecycle_steps": 10}), opt, 400)


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory):
    from geosem.data.synth.generate import generate

    out = tmp_path_factory.mktemp("synth_tiny")
    generate("tiny", out, seed=0, progress=False)
    return out / "VIGOR"


def _protocol_cfg(synth_root, *extra):
    over = [f"{k}={v}" for k, v in TINY.items()]
    over += ["run.deterministic=true", f"data.root={synth_root}", "train.global_batch=2", "train.max_steps=4",
             "data.num_workers=0", "train.val_every=4", "train.val_max_samples=2", "train.image_every=0",
             "train.ckpt_every=0", "train.protocol=denseflow", "train.lr=1e-3", "train.weight_decay=5e-5",
             "model.denseflow.pose_start=0.5", *extra]
    return load_config(CONFIG_DIR / "tiny.yaml", over)


def test_denseflow_protocol_restarts_at_the_pose_phase_and_resumes_exactly(synth_root, tmp_path):
    """4 steps, pose phase from step 2: the AdamW state is new there (its step count restarts) and
    the checkpoint records the phase; runs stopped before and after the restart and resumed end on
    the uninterrupted run's weights bit for bit."""
    from geosem.train.cli_train import train_main
    from geosem.train.fit import fit
    from geosem.train.loop import Trainer

    cfg = _protocol_cfg(synth_root)
    tr = Trainer(cfg, tmp_path / "inproc")
    assert fit(tr) == 0 and tr.state.phase == 1
    steps = {int(s["step"]) for s in tr.optimizer.optimizer.state.values()}
    assert steps == {2}  # two steps since the restart, not four
    full = tmp_path / "full"
    assert train_main(cfg, full, None) == 0
    reference = final_state(full, 4)
    trainer = json.loads((full / "checkpoints" / "step_00000004" / "trainer.json").read_text())
    assert trainer["phase"] == 1
    for stop in (1, 3):  # before and after the restart
        run = tmp_path / f"stop{stop}"
        assert train_main(_protocol_cfg(synth_root), run, None, stop) == 0
        ck = json.loads((run / "checkpoints" / f"step_{stop:08d}" / "trainer.json").read_text())
        assert ck["phase"] == (0 if stop < 2 else 1)
        assert train_main(_protocol_cfg(synth_root), run, "auto") == 0
        assert_same_state(run, reference, 4)


def test_denseflow_protocol_refuses_settings_it_would_ignore():
    from geosem.train.build import check_protocol

    with pytest.raises(ValueError, match="lr_schedule"):
        check_protocol(_cfg(**{"train.protocol": "denseflow", "train.lr_schedule": "cosine"}))
    with pytest.raises(ValueError, match="model.backend"):
        check_protocol(load_config(overrides=["train.protocol=denseflow"]))


# ------------------------------------------------------------------ the CPU-sized configs
@pytest.mark.parametrize("name", ["synth_denseflow", "synth_gs_denseflow"])
def test_cpu_sized_denseflow_configs_train_two_steps(name, synth_root, tmp_path):
    """The CPU-sized DenseFlow / GS-DenseFlow configs (their model sizes, random init, convex
    upsampling) train two steps on the tiny synthetic set and write a checkpoint with finite weights."""
    from geosem.train.cli_train import train_main

    cfg = load_config(name, [f"data.root={synth_root}", "data.synth_preset=tiny", "train.max_steps=2",
                             "train.global_batch=2", "train.val_every=-1", "train.image_every=0",
                             "train.progress=false", "data.num_workers=0"])
    assert cfg.model.denseflow.init == "random" and cfg.model.denseflow.upsample > 1
    assert train_main(cfg, tmp_path / name, None) == 0
    weights, _ = final_state(tmp_path / name, 2)
    assert weights and all(torch.isfinite(v).all() for v in weights.values() if v.is_floating_point())
    log = (tmp_path / name / "train.log").read_text()
    assert "step 2/2" in log


def test_raft_update_block_loads_as_denseflows_non_strict_load(tmp_path):
    """``raft_path``: RAFT's ``module.update_block.*`` names land on our update block (motion encoder,
    separable GRU, flow head, upsampling mask); RAFT's own feature / context encoders are ignored, the
    confidence head (DenseFlow's, not in raft-kitti.pth) keeps its init; a shape mismatch names the key."""
    from geosem.models.denseflow import RAFT_UPDATE_NAMES, ResNetFeatures

    resnet = tmp_path / "resnet18.pth"
    torch.save(ResNetFeatures([8, 8, 16, 16], 2).state_dict(), resnet)
    base = build_model(_cfg())
    own = base.update.state_dict()
    raft = {"module.fnet.conv1.weight": torch.zeros(64, 3, 7, 7)}
    for theirs, ours in RAFT_UPDATE_NAMES.items():
        if theirs.startswith("flow_conf"):
            continue
        for leaf in ("weight", "bias"):
            raft[f"module.update_block.{theirs}.{leaf}"] = own[f"{ours}.{leaf}"] + 0.25
    path = tmp_path / "raft-kitti.pth"
    torch.save(raft, path)
    over = {"model.denseflow.init": "imagenet", "model.denseflow.weights_path": str(resnet),
            "model.denseflow.raft_path": str(path)}
    model = build_model(_cfg(**over))
    u = model.update
    assert torch.equal(u.enc_corr[0].weight, own["enc_corr.0.weight"] + 0.25)
    assert torch.equal(u.gru.vertical.convq.bias, own["gru.vertical.convq.bias"] + 0.25)
    assert torch.equal(u.mask_head[2].weight, own["mask_head.2.weight"] + 0.25)
    assert torch.equal(u.conf_head[0].weight, own["conf_head.0.weight"])  # not in the file: init
    bad = dict(raft)
    bad["module.update_block.flow_head.conv2.weight"] = torch.zeros(3, 32, 3, 3)
    torch.save(bad, path)
    with pytest.raises(ValueError, match="flow_head.conv2.weight"):
        build_model(_cfg(**over))
    torch.save({"module.fnet.conv1.weight": torch.zeros(1)}, path)
    with pytest.raises(ValueError, match="no RAFT update block"):
        build_model(_cfg(**over))


def test_an_imagenet_initialised_checkpoint_evaluates_without_the_weights_file(synth_root, tmp_path):
    """Training needs the ImageNet file; the checkpoint holds every tensor, so ``geosem eval`` of it
    builds without the file (which may live on the training machine only)."""
    from geosem.cli import main
    from geosem.models.denseflow import ResNetFeatures
    from geosem.train.cli_train import train_main

    path = tmp_path / "resnet18-f37072fd.pth"
    torch.save(ResNetFeatures([8, 8, 16, 16], 2).state_dict(), path)
    cfg = _protocol_cfg(synth_root, "train.max_steps=2", "train.val_every=-1",
                        "model.denseflow.init=imagenet", f"model.denseflow.weights_path={path}")
    run = tmp_path / "run"
    assert train_main(cfg, run, None) == 0
    path.unlink()
    assert main(["eval", "--checkpoint", str(run / "checkpoints" / "step_00000002"), "--ransac", "off",
                 "eval.max_samples=2"]) == 0
