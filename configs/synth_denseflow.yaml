# DenseFlow (model.backend: denseflow; docs/model.md "DenseFlow") at CPU size on the synthetic demo
# set, with the shared protocol of synth_fg2_base.yaml (cross-area, unknown orientation, Adam 1e-4).
# DenseFlow's structure and objective (stride-1 layer3, shared feature network, separable GRU, convex
# upsampling, sequence + confidence loss over the projected cells, c^2 least squares, the pose term from
# 62.5% of training, the BEV over each tile, [0, 1] input) at CPU sizes: ResNet18 widths 16-16-32-64
# (64-64-128-256) from a RANDOM init (init: random; the paper configs need ImageNet weights), 64-wide
# correlated features (256), 2 residual blocks in the feature / context networks (6), 32-wide GRU /
# context (128), 3 pyramid levels of radius 3 (4 of radius 4), 4 GRU updates (12), a 21 x 21 BEV (64 x
# 64) upsampled 4x to 84 x 84 (8x to 512 x 512); FP32. camera_height_m 2.5: the synthetic renderer's
# camera height. train.protocol=denseflow (with train.lr=2e-5 ...) runs DenseFlow's protocol here too.
# The model.encoder / FG2 keys of the base are not read by this back end.
base: synth_fg2_base.yaml
run:
  name: synth_denseflow
train:
  grad_clip: 1.0  # DenseFlow's clip
model:
  backend: denseflow
  grid: {n: 21, extent: 35.5, n_z: 1, z_min: -2.5, z_max: -2.5}  # denseflow reads n (and, with
  # extent: grid, the extent)
  denseflow:
    widths: [16, 16, 32, 64]
    layer3_stride: 1
    init: random  # seeded RANDOM init (not DenseFlow's ImageNet ResNets: a CPU / synthetic choice)
    weights_path: ""
    init_seed: 0
    input_norm: none
    extent: tile
    upsample: 4
    loss_cells: projected
    pose_weighting: c2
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
