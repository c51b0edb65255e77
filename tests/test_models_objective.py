"""GS-FG^2 with the shared objective and pose solver; every shipped variant config builds."""

from __future__ import annotations

import glob
from pathlib import Path

import pytest
import torch

from geosem.config import CONFIG_DIR, load_config
from geosem.geometry import SE2
from geosem.models.build import build_model
from geosem.models.testing import TINY_DINOV2, random_batch, tiny_config

CONFIGS = sorted(glob.glob(str(CONFIG_DIR / "synth_*fg2*.yaml"))
                 + glob.glob(str(CONFIG_DIR / "vigor_cross_unknown_*.yaml")))
VARIANTS = {  # name -> (height_mode, geometry, semantic, hard_negative)
    "fg2_dagger": ("learned_softmax", False, False, False),
    "sem_fg2": ("uniform", False, True, False),
    "geo_fg2": ("radial", True, False, False),
    "gs_fg2": ("radial", True, True, True),
}


pytestmark = pytest.mark.usefixtures("one_thread")


def _full_batch(b=2, hw=(32, 64), sat_hw=(32, 32)):
    batch = random_batch(b, hw, sat_hw)
    gen = torch.Generator().manual_seed(3)
    batch["gt_xy_m"] = torch.rand(b, 2, generator=gen) * 4 - 2
    batch["gt_yaw_deg"] = torch.rand(b, generator=gen) * 360 - 180
    batch["sat_mpp"] = torch.full((b,), 72.0 / sat_hw[0])
    batch["tgt_grd_depth"] = torch.rand(b, *hw, generator=gen) * 30 + 1
    batch["tgt_grd_depth_valid"] = torch.rand(b, *hw, generator=gen) > 0.3
    batch["tgt_sat_height"] = torch.rand(b, *sat_hw, generator=gen)
    batch["tgt_grd_sem"] = torch.softmax(torch.randn(b, 3, *hw, generator=gen), 1) * 0.9
    batch["tgt_sat_sem"] = torch.softmax(torch.randn(b, 3, *sat_hw, generator=gen), 1)
    return batch


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_loss_and_pose_for_every_variant(variant):
    mode, geo, sem, hn = VARIANTS[variant]
    extra = {"loss.geometry": geo, "loss.semantic": sem, "loss.hard_negative": hn,
             "model.num_correspondences": 32, "eval.ransac_rounds": 2, "eval.ransac_matches": 64,
             "eval.ransac_hypotheses": 8}
    torch.manual_seed(0)
    model = build_model(tiny_config("cnn_small", mode, **extra)).train()
    batch = _full_batch()
    pred = model(batch)
    losses = model.loss(pred, batch)
    assert "total" in losses and all(v.dtype == torch.float32 and v.dim() == 0 for v in losses.values())
    assert ("height" in losses) == geo and torch.isfinite(losses["total"])
    losses["total"].backward()
    assert model.dustbin.grad is not None and model.ground.pos.grad.abs().sum() > 0
    for ransac in (False, True):
        T, ok = model.predict_pose(pred, batch, ransac=ransac, generator=torch.Generator().manual_seed(0))
        assert isinstance(T, SE2) and T.t.shape == (2, 2) and ok.shape == (2,)


def test_every_fg2_config_loads_with_its_variant_settings():
    names = {Path(p).stem for p in CONFIGS}
    for variant in VARIANTS:
        assert f"synth_{variant}" in names and f"vigor_cross_unknown_{variant}" in names
    for path in CONFIGS:
        cfg = load_config(path)
        variant = next((v for v in VARIANTS if Path(path).stem.endswith(v)), None)
        if variant is None:
            continue  # a base file
        mode, geo, sem, hn = VARIANTS[variant]
        assert (cfg.model.height_mode, cfg.loss.geometry, cfg.loss.semantic, cfg.loss.hard_negative) == (
            mode, geo, sem, hn), path
        beta = 1.0 if cfg.data.dataset == "kitti" else 100.0  # KITTI: orientation known up to +-10 deg
        # the frozen-encoder regime (issue 22) trains at 1e-3 with a cosine decay (non-paper, documented)
        lr = 1e-3 if Path(path).stem.startswith("synth_frozen_") else 1e-4
        assert cfg.loss.beta == beta and cfg.train.lr == lr and cfg.train.weight_decay == 0.0
        assert cfg.data.area == "cross" and cfg.data.orientation == "unknown" and cfg.run.seed == 0
        if path.endswith(f"vigor_cross_unknown_{variant}.yaml"):
            assert cfg.model.encoder.name == "dinov2" and cfg.model.encoder.channels == 1024
            assert (cfg.model.grid.n, cfg.model.grid.n_z) == (41, 11) and cfg.train.global_batch == 24
            assert list(cfg.data.grd_size) == [714, 1428] and list(cfg.data.sat_size) == [630, 630]
            assert cfg.train.epochs == 25 and cfg.train.mixed_precision == "bf16"


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_shipped_configs_build_a_working_model(variant):
    torch.manual_seed(0)
    cfg = load_config(CONFIG_DIR / f"synth_{variant}.yaml")
    synth = build_model(cfg)
    pred = synth(random_batch(1, tuple(cfg.data.grd_size), tuple(cfg.data.sat_size)))
    n = cfg.model.grid.n
    assert pred["desc_grd"].shape == (1, cfg.model.descriptor_dim, n, n)
    # the paper config with a tiny random DINOv2 in place of ViT-L (no weights here)
    hf = "{" + ", ".join(f"{k}: {v}" for k, v in TINY_DINOV2.items()) + "}"
    over = [f"model.encoder.hf_config={hf}", "model.encoder.channels=32", "model.planar_blocks=1"]
    model = build_model(load_config(CONFIG_DIR / f"vigor_cross_unknown_{variant}.yaml", over))
    assert model.grid.n == 41 and model.grid.n_z == 11
    assert (model.radial is not None) == (variant in ("geo_fg2", "gs_fg2"))
    pred = model(random_batch(1, (70, 140), (42, 42)))
    assert pred["desc_grd"].shape == (1, 128, 41, 41) and pred["weights"].shape == (1, 41, 41, 11)
