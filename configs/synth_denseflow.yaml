# DenseFlow (model.backend: denseflow; docs/model.md "DenseFlow") at CPU size on the synthetic demo
# set, with the shared protocol of synth_fg2_base.yaml (cross-area, unknown orientation, Adam 1e-4).
# DenseFlow's structure and objective (stride-1 layer3, shared feature network, separable GRU,
# sequence + confidence loss, the pose term from 62.5% of training) at CPU sizes: ResNet18 widths
# 16-16-32-64 (64-64-128-256), 64-wide correlated features (256), 2 residual blocks in the feature /
# context networks (6), 32-wide GRU / context (128), 3 pyramid levels of radius 3 (4 of radius 4),
# 4 GRU updates (12), a 21 x 21 BEV over +-35.5 m (64 x 64); FP32. camera_height_m 2.5: the synthetic
# renderer's camera height. The model.encoder / FG2 keys of the base are not read by this back end.
base: synth_fg2_base.yaml
run:
  name: synth_denseflow
train:
  grad_clip: 1.0  # DenseFlow's clip
model:
  backend: denseflow
  grid: {n: 21, extent: 35.5, n_z: 1, z_min: -2.5, z_max: -2.5}  # denseflow reads n and extent
  denseflow:
    widths: [16, 16, 32, 64]
    layer3_stride: 1
    weights_path: ""  # seeded random init
    init_seed: 0
    camera_height_m: 2.5
    feat_dim: 64
    refine_blocks: 2
    hidden_dim: 32
    context_dim: 32
    gru: sep
    corr_levels: 3
    corr_radius: 3
    iters: 4
    gamma: 0.8
    lambda_conf: 100.0
    conf_slope: 0.05
    pose_loss: l1
    lambda_pose: 500.0
    pose_start: 0.625
loss:
  geometry: false
  semantic: false
  hard_negative: false
