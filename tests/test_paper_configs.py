"""Every experiment of the paper has a config, and each carries the paper's settings."""


import pytest

from geosem.config import CONFIG_DIR, load_config

CONFIGS = CONFIG_DIR
GS = ("radial", True, True, True)
DAGGER = ("learned_softmax", False, False, False)
GS_VB = ("radial_vertical", True, True, True)  # GS-ViewBridge (App. B.6.2)

# config -> (dataset, area (None: KITTI picks the area by the test split), beta, variant settings)
PAPER = {
    "vigor_cross_unknown_gs_fg2": ("vigor", "cross", 100.0, GS),
    "vigor_cross_unknown_fg2_dagger": ("vigor", "cross", 100.0, DAGGER),
    "vigor_same_unknown_gs_fg2": ("vigor", "same", 100.0, GS),
    "vigor_same_unknown_fg2_dagger": ("vigor", "same", 100.0, DAGGER),
    "dressd_cross_unknown_gs_fg2": ("dressd", "cross", 100.0, GS),
    "dressd_cross_unknown_fg2_dagger": ("dressd", "cross", 100.0, DAGGER),
    "dressd_same_unknown_gs_fg2": ("dressd", "same", 100.0, GS),
    "dressd_same_unknown_fg2_dagger": ("dressd", "same", 100.0, DAGGER),
    "kitti_pm10_gs_fg2": ("kitti", None, 1.0, GS),
    "vigor_cross_unknown_gs_viewbridge": ("vigor", "cross", 100.0, GS_VB),
    "vigor_same_unknown_gs_viewbridge": ("vigor", "same", 100.0, GS_VB),
    "dressd_cross_unknown_gs_viewbridge": ("dressd", "cross", 100.0, GS_VB),
    "dressd_same_unknown_gs_viewbridge": ("dressd", "same", 100.0, GS_VB),
    "kitti_pm10_gs_viewbridge": ("kitti", None, 1.0, GS_VB),
    "kitti_pm10_fg2_dagger": ("kitti", None, 1.0, DAGGER),
}
VIGOR_GRID = ("kitti_pm10_fg2_dagger_vigor_grid", "kitti_pm10_gs_fg2_vigor_grid")  # non-paper variants


@pytest.mark.parametrize("name", sorted(PAPER))
def test_paper_config(name):
    cfg = load_config(CONFIGS / f"{name}.yaml")
    dataset, area, beta, (mode, geo, sem, hn) = PAPER[name]
    assert (cfg.data.dataset, cfg.loss.beta) == (dataset, beta)
    assert area is None or cfg.data.area == area
    assert (cfg.model.height_mode, cfg.loss.geometry, cfg.loss.semantic, cfg.loss.hard_negative) == (
        mode, geo, sem, hn)
    # shared paper settings (App. B.5): frozen DINOv2 ViT-L/14, 41x41x11, 64 bins, 128-d, 1024 matches
    assert cfg.model.encoder.name == "dinov2" and cfg.model.encoder.channels == 1024
    g = cfg.model.grid
    if dataset == "kitti":  # FG^2's KITTI geometry: 99 m, front half-grid, heights +-12.5 m
        assert (g.n, g.n_z, g.extent, g.z_min, g.z_max, g.front_only) == (41, 11, 49.5, -12.5, 12.5, True)
    else:  # paper B.6.1: 41 x 41 x 11 over +-35.5 m and [-10, 10] m
        assert (g.n, g.n_z, g.extent, g.z_min, g.z_max, g.front_only) == (41, 11, 35.5, -10.0, 10.0, False)
    assert cfg.model.encoder.input_norm == "fg2_unit"  # FG^2 feeds DINOv2 the [0, 1] image
    assert (cfg.model.radial_bins, cfg.model.descriptor_dim, cfg.model.num_correspondences) == (64, 128, 1024)
    assert cfg.loss.vce_frame == "tile_centre"  # FG^2's base objective (B.6.1)
    assert (cfg.train.global_batch, cfg.train.lr, cfg.train.weight_decay, cfg.run.seed) == (24, 1e-4, 0.0, 0)
    assert cfg.train.mixed_precision == "bf16" and cfg.run.name == name
    # FG^2's descriptor projection for every variant (B.6.1); FG^2-dagger lifts with FG^2's blocks
    assert cfg.model.projector == "fg2" and list(cfg.model.proj_dims) == [512, 256, 128]
    assert cfg.model.lifting == ("fg2_cross_attention" if mode == "learned_softmax" else "sample")
    assert (cfg.model.fg2_blocks, cfg.model.fg2_heads, cfg.model.fg2_points) == (6, 8, 4)
    if dataset == "kitti":
        noise = (cfg.data.shift_range_m, cfg.data.rot_range_deg, cfg.data.kitti_tile)
        assert noise == (20.0, 10.0, "heading_up")
        assert all(s % 14 == 0 for s in list(cfg.data.grd_size) + list(cfg.data.sat_size))
        # FG^2's KITTI input size and epochs (config.ini [KITTI], kitti_train_test.py)
        assert (list(cfg.data.grd_size), list(cfg.data.sat_size), cfg.train.epochs) == (
            [364, 1232], [504, 504], 100)
    else:
        assert cfg.data.orientation == "unknown" and cfg.train.epochs == 25
    if dataset == "dressd":
        assert cfg.data.label_root == "splits_new" and cfg.data.tile_zoom == 18


@pytest.mark.parametrize("area", ["cross", "same"])
def test_paper_denseflow_configs(area):
    """DenseFlow rows of Table 1 (the published baseline): the denseflow back end at DenseFlow's VIGOR
    sizes, objective and protocol (zexianghui/DenseFlow_localization, docs/model.md)."""
    cfg = load_config(CONFIGS / f"vigor_{area}_unknown_denseflow.yaml")
    df = cfg.model.denseflow
    assert (cfg.data.dataset, cfg.data.area, cfg.data.orientation, cfg.model.backend) == (
        "vigor", area, "unknown", "denseflow")
    assert (list(cfg.data.grd_size), list(cfg.data.sat_size)) == ([320, 640], [512, 512])
    assert list(df.widths) == [64, 64, 128, 256] and df.feat_dim == 256 and df.layer3_stride == 1
    assert (cfg.model.grid.n, df.camera_height_m, df.refine_blocks, df.gru) == (64, 2.0, 6, "sep")
    assert (df.hidden_dim, df.context_dim, df.corr_levels, df.corr_radius, df.iters) == (128, 128, 4, 4, 12)
    assert (df.gamma, df.lambda_conf, df.conf_slope, df.pose_loss, df.lambda_pose, df.pose_start) == (
        0.8, 100.0, 0.05, "l1", 500.0, 0.625)
    # issue 25: ImageNet ResNets, [0, 1] input, the tile's extent, 8x convex upsampling to 512 px,
    # projected loss cells, the c^2 least squares
    assert (df.init, df.input_norm, df.extent, df.upsample, df.loss_cells, df.pose_weighting) == (
        "imagenet", "none", "tile", 8, "projected", "c2")
    assert cfg.model.grid.n * df.upsample == cfg.data.sat_size[0]
    assert cfg.train.grad_clip == 1.0
    assert not (cfg.loss.geometry or cfg.loss.semantic or cfg.loss.hard_negative)
    # DenseFlow's protocol: AdamW 2e-5, wd 5e-5, OneCycle 5 % over 400100 steps, restart at epoch 25
    # of 40, batch 16, FP32
    t = cfg.train
    assert (t.protocol, t.lr, t.weight_decay, t.onecycle_pct, t.onecycle_steps) == (
        "denseflow", 2e-5, 5e-5, 0.05, 400100)
    assert (t.global_batch, t.epochs, t.mixed_precision, t.lr_schedule, cfg.run.seed) == (
        16, 40, "no", "constant", 0)
    assert df.pose_start * t.epochs == 25


@pytest.mark.parametrize("area", ["cross", "same"])
def test_paper_gs_denseflow_configs(area):
    """GS-DenseFlow rows of Table 1 (B.6.3): the DenseFlow config plus the GeoSem terms at unit weight."""
    cfg = load_config(CONFIGS / f"vigor_{area}_unknown_gs_denseflow.yaml")
    assert (cfg.data.area, cfg.model.backend, cfg.model.denseflow.geosem) == (area, "denseflow", True)
    m = cfg.model
    assert (m.grid.n, m.grid.n_z, m.denseflow.feat_dim, m.semantic_hidden) == (64, 11, 256, 64)
    assert cfg.loss.geometry and cfg.loss.semantic and cfg.loss.hard_negative
    assert (cfg.loss.lambda_g, cfg.loss.lambda_s, cfg.loss.lambda_h) == (1.0, 1.0, 1.0)
    # the paper's shared protocol (App. B.5; B.6.3 departs only in the objective), GeoSem's metric grid
    t, df = cfg.train, m.denseflow
    assert (t.protocol, t.lr, t.weight_decay, t.global_batch, t.epochs, t.mixed_precision) == (
        "shared", 1e-4, 0.0, 24, 25, "bf16")
    assert (df.extent, m.grid.extent, df.init, df.upsample, df.pose_weighting) == (
        "grid", 35.5, "imagenet", 8, "c2")


@pytest.mark.parametrize("name", VIGOR_GRID)
def test_kitti_vigor_grid_variants_keep_geosems_former_setting(name):
    """The non-paper KITTI variants: the VIGOR grid, 378 x 1246 and 25 epochs, otherwise the paper config."""
    cfg, paper = load_config(name), load_config(name.replace("_vigor_grid", ""))
    g = cfg.model.grid
    assert (g.n, g.extent, g.z_min, g.z_max, g.front_only) == (41, 35.5, -10.0, 10.0, False)
    assert (list(cfg.data.grd_size), cfg.train.epochs) == ([378, 1246], 25)
    assert cfg.model.lifting == paper.model.lifting and cfg.loss == paper.loss
