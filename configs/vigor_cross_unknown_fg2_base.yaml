# VIGOR cross-area, unknown orientation: the paper's GS-FG^2 training settings (App. B.5, B.6.1),
# shared by the four ablation variants (vigor_cross_unknown_{fg2_dagger,sem_fg2,geo_fg2,gs_fg2}.yaml).
# Set the two local paths before use:
#   data.root=/path/to/VIGOR  model.encoder.path=/path/to/dinov2-large   (nothing is downloaded)
run:
  seed: 0
  device: auto
data:
  dataset: vigor
  root: data/VIGOR
  synth_preset: ""
  label_root: splits__corrected
  area: cross
  train_cities: [NewYork, Seattle]
  test_cities: [SanFrancisco, Chicago]
  positives_only: true
  orientation: unknown  # random roll in [-180, 180); the label is the yaw of the applied roll
  grd_size: [714, 1428]  # -> 51 x 102 DINOv2 tokens
  sat_size: [630, 630]  # -> 45 x 45 tokens, resized to 41 x 41
model:
  backend: fg2
  encoder:
    name: dinov2  # frozen DINOv2 ViT-L/14 (1024 channels), BF16 feature region
    path: ""  # REQUIRED: local folder with the ViT-L/14 weights (config.json + model.safetensors)
    channels: 1024
    radial_blocks: [11, 23]
    imagenet_norm: true
    trainable: false
  grid: {n: 41, extent: 35.5, n_z: 11, z_min: -10.0, z_max: 10.0}
  radial_bins: 64
  radial_max_m: 35.0
  lifting: sample  # single sampling (GS-FG2, Sem, Geo); FG2-dagger: fg2_cross_attention
  # single-sampling variants: six planar blocks at FG2's block width (1024, 8 heads, FFN 1024 wide),
  # so that FG2's descriptor projection gets the 1024-channel BEV it was built for (paper B.6.1)
  planar_blocks: 6
  planar_dim: 1024
  planar_heads: 8
  planar_ffn_ratio: 1.0
  # FG2-dagger (lifting fg2_cross_attention): FG2's ground branch at FG2's sizes
  fg2_blocks: 6
  fg2_heads: 8
  fg2_points: 4
  fg2_ffn_ratio: 1.0
  fg2_dropout: 0.1
  projector: fg2  # FG2's descriptor projection for both views (paper B.6.1)
  proj_dims: [512, 256, 128]
  proj_attn_layers: 3
  proj_attn_heads: 8
  proj_norm: global_batch  # BatchNorm over the global batch on any process count (FG2's code: per_process)
  descriptor_dim: 128
  semantic_hidden: 64
  num_classes: 3
  temperature: 0.1
  dustbin_init: 1.0
  num_correspondences: 1024
loss:
  beta: 100.0  # unknown orientation
  vce_frame: tile_centre  # FG^2's VCE: virtual points around the tile centre (B.6.1)
  lambda_g: 1.0
  lambda_s: 1.0
  lambda_h: 1.0
train:
  global_batch: 24
  epochs: 25
  lr: 1.0e-4  # Adam
  weight_decay: 0.0
  mixed_precision: bf16  # features in BF16; matching, losses and pose solving in FP32
