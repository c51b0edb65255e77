# DenseFlow (Song et al., NeurIPS 2023) on VIGOR cross-area, unknown orientation (paper Table 1 row
# "DenseFlow": the published result, Table 1 "published baselines follow the cited comparisons", so
# trained as DenseFlow's code trains it): model.backend denseflow (docs/model.md "DenseFlow"), sizes,
# objective and protocol of DenseFlow's VIGOR code (zexianghui/DenseFlow_localization: models_vigor.py,
# op_flow/*.py, BEV_VIGOR_train.py, dataLoader/Vigor_dataset.py; checked in docs/model.md): panorama
# 320 x 640 and satellite 512 x 512 in [0, 1] (no ImageNet normalisation), both ResNet18s from
# torchvision's ImageNet weights (REQUIRED, below) to a stride-1 layer3 (stride 8: 40 x 80 ground,
# 64 x 64 satellite features), a 64 x 64 ground-plane BEV over each sample's whole tile (extent: tile,
# the city's metres per pixel) under a 2 m camera height, a shared 6-block feature network, RAFT's
# estimator (4 levels of radius 4, separable GRU, 12 updates) with convex 8x upsampling, the sequence +
# confidence loss over the projected pixels at 512 x 512 and, from 62.5% of training (epoch 25 of 40),
# the 500-weighted pose term of the c^2-weighted least squares. Protocol (train.protocol: denseflow):
# AdamW 2e-5, weight decay 5e-5, linear OneCycle with 5% warm-up over 400100 steps (as their code), a new
# optimiser and scheduler at epoch 25, batch 16, 40 epochs, FP32, clip 1.0. The model.encoder / FG2 keys
# of the base are not read by this back end. Set the local paths (nothing is downloaded):
#   data.root=/path/to/VIGOR model.denseflow.weights_path=/path/to/resnet18-f37072fd.pth
base: vigor_cross_unknown_fg2_base.yaml
run:
  name: vigor_cross_unknown_denseflow
data:
  grd_size: [320, 640]  # DenseFlow's panorama size
  sat_size: [512, 512]  # DenseFlow's satellite size
train:
  protocol: denseflow  # AdamW + OneCycle per phase, restarted at model.denseflow.pose_start
  lr: 2.0e-5  # DenseFlow's AdamW learning rate (the OneCycle peak)
  weight_decay: 5.0e-5  # DenseFlow's wdecay
  onecycle_pct: 0.05
  onecycle_steps: 400100  # DenseFlow's num_steps (40 x 10000) + 100, whatever the data set's size
  global_batch: 16  # DenseFlow's batch
  epochs: 40  # DenseFlow's epochs (the pose phase from epoch 25)
  mixed_precision: "no"  # FP32 (DenseFlow's code runs without --mixed_precision)
  grad_clip: 1.0  # DenseFlow's clip
model:
  backend: denseflow
  grid: {n: 64, extent: 35.5, n_z: 1, z_min: -2.0, z_max: -2.0}  # 64 x 64 BEV cells (8 px each); the
  # metric extent follows the tile (model.denseflow.extent: tile), so 35.5 is only the reference scale
  denseflow:
    widths: [64, 64, 128, 256]  # ResNet18 stem, layer1, layer2, layer3
    layer3_stride: 1  # DenseFlow's layer3 (stride 8 features)
    init: imagenet  # DenseFlow's ImageNet ResNet18 layers: training refuses to start without weights_path
    weights_path: ""  # REQUIRED: local torchvision resnet18-f37072fd.pth (ImageNet; layer3 not loaded)
    raft_path: ""  # DenseFlow's op_flow/raft-kitti.pth (their repository) for their estimator init;
    # "" = the estimator from the seeded init (the one remaining difference in initialisation)
    init_seed: 0  # the layers the file does not hold (stride-1 layer3, the estimator)
    input_norm: none  # [0, 1] RGB, as DenseFlow's loader (its Normalize is commented out)
    extent: tile  # the BEV covers each sample's tile (64 cells of 8 px at the city's metres per pixel)
    upsample: 8  # RAFT's convex upsampling: losses and the pose fit at 512 x 512 pixels
    loss_cells: projected  # every pixel of the projection mask, on the tile or not (DenseFlow's)
    pose_weighting: c2  # DenseFlow's least squares: centroids by c, cross-covariance by c^2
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
