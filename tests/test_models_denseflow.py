"""DenseFlow back end: contract keys, flow conventions, pose from a planted flow, gradients,
local ResNet18 weights, BF16 region, a short training whose loss falls."""

from __future__ import annotations

import json
import math

import pytest
import torch

from geosem.config import load_config
from geosem.geometry import SE2, BEVGrid
from geosem.models.build import build_model, register_all
from geosem.models.denseflow import DenseFlow, ResNetFeatures, confidence_term, gt_flow
from geosem.models.registry import BACKENDS
from geosem.models.testing import random_batch, random_targets

pytestmark = pytest.mark.usefixtures("one_thread")

GRD, SAT = (32, 64), (32, 32)
TINY = {
    "model.backend": "denseflow", "model.grid.n": 9, "model.grid.extent": 4.0,
    "model.denseflow.widths": "[8,8,16,16]", "model.denseflow.feat_dim": 16,
    "model.denseflow.hidden_dim": 16, "model.denseflow.context_dim": 8,
    "model.denseflow.corr_levels": 2, "model.denseflow.corr_radius": 2, "model.denseflow.iters": 3,
    "model.denseflow.refine_blocks": 1, "train.mixed_precision": "no", "model.denseflow.init": "random",
}


def _cfg(**extra):
    items = {**TINY, **extra}
    return load_config(overrides=[f"{k}={v}" for k, v in items.items()])


def _batch(b=2, seed=0):
    batch = random_targets(random_batch(b, GRD, SAT, seed=seed), GRD, SAT, seed=seed)
    batch["sat_mpp"] = torch.full((b,), 9.0 / SAT[0])  # the tile spans 9 m: sat cells = BEV cells
    return batch


def _planted(model, batch):
    """A pred whose final flow is the ground-truth flow, with confident valid cells."""
    n = model.grid.n
    target, on_tile = gt_flow(batch, model.grid, n, torch.device("cpu"))
    return {"flows": target[None].repeat(2, 1, 1, 1, 1),
            "conf_logit": torch.full((len(target), 1, n, n), 8.0), "valid_grd": on_tile,
            "valid_sat": torch.ones_like(on_tile)}


def test_registered_and_contract_keys():
    register_all()
    assert "denseflow" in BACKENDS
    model = build_model(_cfg())
    assert isinstance(model, DenseFlow)
    pred = model(_batch())
    assert pred["flows"].shape == (3, 2, 2, 9, 9) and pred["conf_logit"].shape == (2, 1, 9, 9)
    assert pred["conf_logits"].shape == (3, 2, 1, 9, 9)
    assert torch.equal(pred["conf_logits"][-1], pred["conf_logit"])
    assert pred["match_logits"].shape == (2, 81, 81)
    assert pred["desc_grd"].shape == (2, 16, 9, 9) and pred["desc_sat"].shape == (2, 16, 9, 9)
    assert pred["valid_grd"].shape == (2, 9, 9) and pred["valid_grd"].dtype == torch.bool
    T, ok = model.predict_pose(pred, _batch(), ransac=False)
    assert T.t.shape == (2, 2) and ok.shape == (2,)
    assert set(model.loss(pred, _batch())) == {"flow", "conf", "pose", "total"}


def test_gt_flow_conventions_east_shift_is_plus_one_column():
    """Tile 9 m over 9 sat cells, BEV pitch 1 m: identity pose -> zero flow; camera 1 m east of
    the tile centre -> every ground cell lands one column right; north -> one row up."""
    grid = BEVGrid(n=9, extent=4.0, n_z=1, z_min=-1.65, z_max=-1.65)
    batch = _batch(b=3)
    batch["gt_yaw_deg"] = torch.zeros(3)
    batch["gt_xy_m"] = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    flow, on_tile = gt_flow(batch, grid, 9, torch.device("cpu"))
    assert torch.allclose(flow[0], torch.zeros(2, 9, 9), atol=1e-5) and on_tile[0].all()
    assert torch.allclose(flow[1, 0], torch.ones(9, 9), atol=1e-5)
    assert torch.allclose(flow[1, 1], torch.zeros(9, 9), atol=1e-5)
    assert torch.allclose(flow[2, 1], -torch.ones(9, 9), atol=1e-5)  # north = row - 1
    assert not on_tile[1, :, -1].any() and on_tile[1, :, :-1].all()  # the east column leaves the tile


@pytest.mark.parametrize("ransac", [False, True])
def test_planted_flow_recovers_the_pose(ransac):
    model = build_model(_cfg(**{"eval.ransac_rounds": 2, "eval.ransac_matches": 64,
                                "eval.ransac_hypotheses": 8}))
    batch = _batch(b=3, seed=3)
    batch["gt_yaw_deg"] = torch.tensor([30.0, -100.0, 170.0])
    batch["gt_xy_m"] = torch.tensor([[0.5, -0.7], [-1.0, 0.3], [0.2, 0.9]])
    gen = torch.Generator().manual_seed(0)
    T, ok = model.predict_pose(_planted(model, batch), batch, ransac=ransac, generator=gen)
    T_gt = SE2.from_yaw_t(batch["gt_yaw_deg"], batch["gt_xy_m"])
    assert ok.all()
    assert torch.allclose(T.t, T_gt.t, atol=1e-3)
    assert torch.allclose(T.R, T_gt.R, atol=1e-4)


def test_pose_weights_are_the_confidence():
    """A corrupted half of the cells with zero confidence does not move the pose."""
    model = build_model(_cfg())
    batch = _batch(b=1)
    batch["gt_yaw_deg"], batch["gt_xy_m"] = torch.tensor([45.0]), torch.tensor([[0.3, 0.2]])
    pred = _planted(model, batch)
    pred["flows"][:, :, :, :4] += 3.0
    pred["conf_logit"][:, :, :4] = -40.0
    T, ok = model.predict_pose(pred, batch, ransac=False)
    assert ok.all() and torch.allclose(T.t, batch["gt_xy_m"], atol=1e-3)


def test_confidence_term_rewards_confidence_on_low_error_cells():
    """DenseFlow's confidence loss: confident where the error is below the mean is cheaper than the
    reverse; errors 1 and 3 (mean 2, std sqrt 2: z = -+1/sqrt 2) with c = 1, 0 sum to
    2 x sigmoid(-slope / sqrt 2) (written out)."""
    err = torch.tensor([[[1.0, 3.0]]])
    mask = torch.ones(1, 1, 2, dtype=torch.bool)
    right = torch.tensor([[[1.0, 0.0]]])  # confident on the low-error cell (probabilities)
    wrong = 1 - right
    slope = 0.05
    z = 1.0 / 2**0.5
    expected = 2 * torch.sigmoid(torch.tensor(-slope * z))
    assert torch.allclose(confidence_term(err, right, mask, slope), expected, atol=1e-6)
    assert confidence_term(err, wrong, mask, slope) > confidence_term(err, right, mask, slope)
    # no masked cell (or equal errors): zero, with finite gradients
    e0, c0 = err.clone().requires_grad_(True), right.clone().requires_grad_(True)
    out = confidence_term(e0, c0, torch.zeros_like(mask), slope)
    out.backward()
    assert out == 0 and torch.isfinite(e0.grad).all() and torch.isfinite(c0.grad).all()


def test_l1_pose_term_in_pixels_and_wrapped_degrees():
    """1 m east, 2 m north at 0.5 m/px and a yaw of 179 vs -179 deg: 2 + 4 px + 2 deg = 8."""
    model = build_model(_cfg())
    batch = _batch(b=1)
    batch["sat_mpp"] = torch.tensor([0.5])
    T_gt = SE2.from_yaw_t(torch.tensor([-179.0]), torch.tensor([[0.0, 0.0]]))
    T_hat = SE2.from_yaw_t(torch.tensor([179.0]), torch.tensor([[1.0, 2.0]]))
    pose = model.pose_term(T_hat, T_gt, torch.tensor([True]), batch)
    assert torch.allclose(pose, torch.tensor(8.0), atol=1e-3)
    assert model.pose_term(T_hat, T_gt, torch.tensor([False]), batch) == 0  # unsolved: left out


def test_pose_term_starts_at_pose_start():
    """Before ``pose_start`` of training (``batch['_progress']``) the total has no pose term."""
    model = build_model(_cfg())
    batch = _batch()
    pred = model(batch)
    early = model.loss(pred, {**batch, "_progress": 0.5})
    late = model.loss(pred, {**batch, "_progress": 0.7})
    assert torch.allclose(early["total"], early["flow"] + 100.0 * early["conf"])
    assert torch.allclose(late["total"], late["flow"] + 100.0 * late["conf"] + 500.0 * late["pose"])


def test_diagnose_reads_the_level0_correlation():
    """GT 1 m east, yaw 0: every ground cell's target is one satellite cell to the right. A
    correlation planted at the GT-target cells ([B, Ns, Ng]) gives zero error; the real model's
    output gives finite figures."""
    import numpy as np

    from geosem.analysis.diagnose import batch_rows, summarize

    cfg = _cfg()
    model = build_model(cfg)
    batch = _batch()
    batch["gt_yaw_deg"], batch["gt_xy_m"] = torch.zeros(2), torch.tensor([[1.0, 0.0], [1.0, 0.0]])
    batch["_index"], batch["sample_id"] = torch.arange(2), ["a", "b"]
    pred = model(batch)
    rows, _, _ = batch_rows(pred, batch, cfg)
    s = summarize(rows, np.concatenate([r["_err"] for r in rows]))
    assert all(math.isfinite(s[k]) for k in ("valid_cell_ratio", "corr_err_mean_m", "corr_3m_pct"))
    n = model.grid.n
    target, on_tile = gt_flow(batch, model.grid, n, torch.device("cpu"))
    col = (torch.arange(n)[None, None, :] + target[:, 0]).round().long().clamp(0, n - 1)
    row = (torch.arange(n)[None, :, None] + target[:, 1]).round().long().clamp(0, n - 1)
    planted = torch.zeros(2, n * n, n * n)
    planted.scatter_(1, (row * n + col).reshape(2, 1, -1), 10.0)
    rows, _, c = batch_rows({**pred, "match_logits": planted}, batch, cfg)
    used = c.used
    assert used.any() and torch.allclose(c.err_m[used], torch.zeros(int(used.sum())), atol=1e-4)
    assert all(r["corr_1m_pct"] == 100.0 for r in rows)


def test_every_loss_term_has_gradients():
    model = build_model(_cfg()).train()
    batch = _batch()
    terms = model.loss(model(batch), batch)
    for name in ("flow", "conf", "pose"):
        model.zero_grad()
        terms[name].backward(retain_graph=True)
        flow_g = model.update.flow_head[-1].weight.grad
        assert flow_g is not None and flow_g.abs().sum() > 0, name
        assert model.enc_grd.conv1.weight.grad.abs().sum() > 0, name
    for name in ("conf", "pose"):  # both train the confidence head
        model.zero_grad()
        terms[name].backward(retain_graph=True)
        assert model.update.conf_head[-1].weight.grad.abs().sum() > 0, name


def test_loss_falls_on_a_fixed_batch():
    torch.manual_seed(0)
    model = build_model(_cfg()).train()
    batch = _batch(b=2, seed=1)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(25):
        total = model.loss(model(batch), batch)["total"]
        opt.zero_grad()
        total.backward()
        opt.step()
        losses.append(float(total.detach()))
    assert sum(losses[-5:]) / 5 < 0.7 * sum(losses[:5]) / 5, losses


def test_local_resnet_weights_load_and_bad_path_fails(tmp_path):
    src = ResNetFeatures([8, 8, 16, 16])
    state = {k: v + 0.5 if v.is_floating_point() else v for k, v in src.state_dict().items()}
    state["fc.weight"] = torch.zeros(10, 16)  # torchvision extras are ignored
    path = tmp_path / "resnet18.pth"
    torch.save(state, path)
    imagenet = {"model.denseflow.init": "imagenet", "model.denseflow.weights_path": str(path)}
    model = build_model(_cfg(**imagenet, **{"model.denseflow.layer3_stride": 2}))
    assert torch.equal(model.enc_sat.conv1.weight, state["conv1.weight"])
    assert torch.equal(model.enc_grd.layer3[1].bn2.weight, state["layer3.1.bn2.weight"])
    # DenseFlow's stride-1 layer3 keeps its own init; the rest loads
    model = build_model(_cfg(**imagenet))
    assert torch.equal(model.enc_grd.layer2[0].conv1.weight, state["layer2.0.conv1.weight"])
    assert not torch.equal(model.enc_grd.layer3[1].bn2.weight, state["layer3.1.bn2.weight"])
    with pytest.raises(ValueError, match="weights_path"):
        build_model(_cfg(**{**imagenet, "model.denseflow.weights_path": str(tmp_path / "missing.pth")}))
    with pytest.raises(ValueError, match="init=random"):  # a file with the random init: ambiguous
        build_model(_cfg(**{"model.denseflow.weights_path": str(path)}))


def test_imagenet_init_without_weights_names_the_torchvision_file():
    """``init: imagenet`` (the default and the paper configs') refuses an empty weights_path,
    naming the key and torchvision's ImageNet ResNet18 file to place there."""
    with pytest.raises(ValueError, match=r"model.denseflow.weights_path is empty.*resnet18-f37072fd\.pth"):
        build_model(_cfg(**{"model.denseflow.init": "imagenet"}))


def test_input_normalisation_is_the_models_and_none_by_default():
    """``input_norm: none`` (DenseFlow's loader: [0, 1] RGB, Normalize commented out) feeds the
    ResNets the batch as it is; ``imagenet`` standardises it inside the encoder."""
    from geosem.models.config import DenseFlowConfig

    assert DenseFlowConfig().input_norm == "none"
    x = torch.rand(1, 3, 16, 16)
    plain = ResNetFeatures([4, 4, 4, 4], input_norm="none")
    inet = ResNetFeatures([4, 4, 4, 4], input_norm="imagenet")
    inet.load_state_dict(plain.state_dict())
    plain.eval(), inet.eval()
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    assert torch.allclose(inet(x), plain((x - mean) / std), atol=1e-6)
    assert not torch.allclose(inet(x), plain(x), atol=1e-3)
    with pytest.raises(ValueError, match="input_norm"):
        ResNetFeatures([4, 4, 4, 4], input_norm="0-255")


def test_resnet_batchnorm_is_global_batch_by_default_and_keeps_the_names():
    from geosem.models.batchnorm import GlobalBatchNorm2d

    glob, local = build_model(_cfg()), build_model(_cfg(**{"model.denseflow.norm": "per_process"}))
    assert isinstance(glob.enc_grd.layer2[0].bn1, GlobalBatchNorm2d)
    assert type(local.enc_grd.layer2[0].bn1) is torch.nn.BatchNorm2d
    assert [(k, v.shape) for k, v in glob.state_dict().items()] == \
        [(k, v.shape) for k, v in local.state_dict().items()]
    with pytest.raises(Exception, match="global_batch"):
        build_model(_cfg(**{"model.denseflow.norm": "sync"}))


def test_bf16_region_keeps_outputs_fp32():
    model = build_model(_cfg(**{"train.mixed_precision": "bf16"}))
    pred = model(_batch())
    assert all(v.dtype in (torch.float32, torch.bool) for v in pred.values())
    assert torch.isfinite(model.loss(pred, _batch())["total"])


def test_checkpoint_state_round_trip():
    a, b = build_model(_cfg()), build_model(_cfg(**{"model.denseflow.init_seed": 1}))
    assert not torch.equal(a.fnet.out.weight, b.fnet.out.weight)
    b.load_trainable_state_dict(a.trainable_state_dict())
    assert torch.equal(a.fnet.out.weight, b.fnet.out.weight)
    with pytest.raises(ValueError, match="does not fit"):
        b.load_trainable_state_dict({})


def _train_cli(run_dir, resume=None, stop_at_step=0):
    from pathlib import Path

    from geosem.train.cli_train import train_main

    root = Path(__file__).resolve().parents[1]
    over = [f"{k}={v}" for k, v in TINY.items() if k != "model.grid.extent"]
    over += ["run.deterministic=true", "train.global_batch=2", "train.max_steps=4", "data.num_workers=0",
             "train.val_every=4", "train.val_max_samples=4", "train.image_every=0", "train.ckpt_every=0"]
    cfg = load_config(root / "configs" / "tiny.yaml", over)
    return train_main(cfg, Path(run_dir), resume, stop_at_step)


def test_geosem_train_resume_is_exact_and_eval_runs(tmp_path):
    from safetensors.torch import load_file

    from geosem.cli import main

    full, parts = tmp_path / "full", tmp_path / "parts"
    assert _train_cli(full) == 0
    assert _train_cli(parts, None, 2) == 0 and _train_cli(parts, "auto") == 0
    a = load_file(str(full / "checkpoints" / "step_00000004" / "model.safetensors"))
    b = load_file(str(parts / "checkpoints" / "step_00000004" / "model.safetensors"))
    assert sorted(a) == sorted(b) and all(torch.equal(a[k], b[k]) for k in a)
    assert main(["eval", "--checkpoint", str(full), "--ransac", "both", "eval.max_samples=4"]) == 0
    out = tmp_path / "diag"
    assert main(["diagnose", "--checkpoint", str(full), "--max-samples", "4", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert all(math.isfinite(summary[k]) for k in ("valid_cell_ratio", "corr_err_mean_m", "corr_1m_pct"))


# ------------------------------------------------------------------ GS-DenseFlow (B.6.3)
GS = {"model.denseflow.geosem": "true", "model.denseflow.extent": "grid", "model.grid.n_z": 3,
      "model.radial_bins": 8,
      "model.radial_hidden": 16, "model.vertical_hidden": 8, "model.semantic_hidden": 8}


def _gs_batch():
    """Every cell one confident class, so same-class hard negatives exist."""
    batch = _batch()
    for key in ("tgt_grd_sem", "tgt_sat_sem"):
        batch[key] = torch.zeros_like(batch[key])
        batch[key][:, 0] = 1.0
    return batch


def test_gs_column_normalisation_and_geometric_confidence():
    model = build_model(_cfg(**GS))
    pred = model(_gs_batch())
    j = pred["height_weights"] * pred["likelihood"]  # j = ell * v
    mass = j.sum(-1)
    assert torch.allclose(pred["mass_grd"], mass, atol=1e-6)
    assert torch.allclose(pred["weights"], j / mass.clamp_min(1e-6)[..., None], atol=1e-6)
    full = mass >= 1e-6
    col = pred["weights"].sum(-1)
    assert full.any() and torch.allclose(col[full], torch.ones(int(full.sum())), atol=1e-5)
    expected = torch.sigmoid(pred["conf_logit"]).flatten(1) * mass.flatten(1) * pred["valid_grd"].flatten(1)
    assert torch.allclose(model.confidence(pred), expected, atol=1e-6)
    assert pred["match_logits"].shape == (2, 81, 81) and pred["sem_logits_sat"].shape == (2, 3, 9, 9)


def test_gs_every_loss_term_has_gradients():
    model = build_model(_cfg(**GS)).train()
    batch = _gs_batch()
    terms = model.loss(model(batch), batch)
    reaches = {"flow": model.update.flow_head[-1], "pose": model.update.conf_head[-1],
               "surface": model.radial.out, "radial_dist": model.radial.out, "depth": model.radial.out,
               "height": model.vertical.fc2, "ce_grd": model.semantic.mlp[-1],
               "ce_sat": model.semantic.mlp[-1],
               "hn": model.fnet.out}
    for name in ("geom", "semantic", *reaches):
        assert name in terms and terms[name] > 0, name
        model.zero_grad()
        terms[name].backward(retain_graph=True)
        grads = [p.grad.abs().sum() for p in model.parameters() if p.grad is not None]
        assert grads and sum(grads) > 0, name
        mod = reaches.get(name)
        if mod is not None:
            assert mod.weight.grad is not None and mod.weight.grad.abs().sum() > 0, name
    base = terms["flow"] + 100.0 * terms["conf"] + 500.0 * terms["pose"]  # DenseFlow's weights
    assert torch.allclose(terms["total"], base + terms["geom"] + terms["semantic"] + terms["hn"], rtol=1e-5)


def test_gs_loss_falls_on_a_fixed_batch():
    model = build_model(_cfg(**GS)).train()
    batch = _gs_batch()
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(20):
        total = model.loss(model(batch), batch)["total"]
        opt.zero_grad()
        total.backward()
        opt.step()
        losses.append(float(total.detach()))
    assert sum(losses[-4:]) / 4 < 0.8 * sum(losses[:4]) / 4, losses
