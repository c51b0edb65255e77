# DenseFlow (Song et al., NeurIPS 2023) on VIGOR cross-area, unknown orientation (paper Table 1 row
# "DenseFlow"): model.backend denseflow (docs/model.md "DenseFlow"), sizes and objective as in
# DenseFlow's VIGOR code (zexianghui/DenseFlow_localization: models_vigor.py, op_flow/*.py,
# BEV_VIGOR_train.py, dataLoader/Vigor_dataset.py; checked in docs/model.md): panorama 320 x 640,
# satellite 512 x 512, ResNet18 to a stride-1 layer3 (stride 8: 40 x 80 ground, 64 x 64 satellite
# features), a 64 x 64 ground-plane BEV over the tile under a 2 m camera height, a shared 6-block
# feature network, RAFT's estimator (4 levels of radius 4, separable GRU, 12 updates), the sequence
# + confidence loss and, from 62.5% of training (epoch 25 of 40), the 500-weighted pose term.
# Kept from the shared protocol of vigor_cross_unknown_fg2_base.yaml (App. B.5: Adam 1e-4, 25 epochs,
# global batch 24, seed 0, rotations in [-180, 180), BF16 features), not DenseFlow's AdamW 2e-5 /
# one-cycle / 40 epochs / batch 16; gradient clipping at 1.0 as DenseFlow's. The model.encoder / FG2
# keys of the base are not read by this back end. Set data.root (and model.denseflow.weights_path to
# a local ImageNet ResNet18 state dict for the published initialisation; nothing is downloaded).
base: vigor_cross_unknown_fg2_base.yaml
run:
  name: vigor_cross_unknown_denseflow
data:
  grd_size: [320, 640]  # DenseFlow's panorama size
  sat_size: [512, 512]  # DenseFlow's satellite size
train:
  grad_clip: 1.0  # DenseFlow's clip
model:
  backend: denseflow
  grid: {n: 64, extent: 35.5, n_z: 1, z_min: -2.0, z_max: -2.0}  # 64 x 64 BEV cells (8 px each)
  denseflow:
    widths: [64, 64, 128, 256]  # ResNet18 stem, layer1, layer2, layer3
    layer3_stride: 1  # DenseFlow's layer3 (stride 8 features)
    weights_path: ""  # local torchvision/timm resnet18 state dict; "" = seeded random init
    init_seed: 0
    camera_height_m: 2.0  # DenseFlow's VIGOR grd_height
    feat_dim: 256
    refine_blocks: 6
    hidden_dim: 128
    context_dim: 128
    gru: sep
    corr_levels: 4
    corr_radius: 4
    iters: 12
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
