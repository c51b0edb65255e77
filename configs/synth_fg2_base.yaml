# CPU versions of the FG^2 ablation variants on the synthetic demo set (generated on first use):
# the paper's protocol (cross-area, unknown orientation, beta 100, Adam 1e-4) at CPU sizes.
# Departures from the paper, for CPU speed: cnn_small encoder (trained: a random frozen CNN is a
# weak feature extractor), a 21 x 21 x 11 grid over the same +-35.5 m (pitch 3.55 m instead of
# 1.775 m), two 64-wide planar blocks, 64-d descriptors, FP32 (CPU BF16 convolutions take a slow
# path); FG2's descriptor projection with 64-wide conv blocks (FG2: 512, 256, 128) and, for
# FG2-dagger, two 64-wide cross-attention blocks (FG2: six at 1024). Synthetic tiles cover the
# ground of a real 640-px VIGOR tile. synth_light_*.yaml: the light model (per-cell MLP projector).
run:
  seed: 0
  device: cpu
data:
  dataset: vigor
  synth_preset: demo  # data.synth_preset=study: the larger set (docs/synthetic.md); the root follows
  root: data_cache/synth_${data.synth_preset}/VIGOR
  synthetic_targets: exact  # exact | teacher_like (derived once into <root>/targets_teacher_like)
  label_root: splits__corrected
  area: cross
  train_cities: [SynthA, SynthB]
  test_cities: [SynthC, SynthD]
  orientation: unknown
  grd_size: [64, 128]  # -> 8 x 16 cnn_small features
  sat_size: [128, 128]  # -> 16 x 16, resized to 21 x 21
  num_workers: 1
model:
  backend: fg2
  encoder: {name: cnn_small, channels: 64, trainable: true, imagenet_norm: true, init_seed: 0}
  grid: {n: 21, extent: 35.5, n_z: 11, z_min: -10.0, z_max: 10.0}
  radial_bins: 64
  radial_max_m: 35.0
  radial_hidden: 64
  lifting: sample  # FG2-dagger: fg2_cross_attention
  planar_blocks: 2
  planar_heads: 4
  planar_dim: 64
  fg2_blocks: 2  # FG2: 6
  fg2_heads: 8
  fg2_points: 4
  fg2_ffn_ratio: 1.0
  projector: fg2  # FG2's descriptor projection (paper B.6.1) at CPU widths
  proj_dims: [64, 64]  # FG2: [512, 256, 128]
  proj_attn_layers: 3
  proj_attn_heads: 8
  proj_norm: global_batch  # BatchNorm over the global batch on any process count (FG2's code: per_process)
  descriptor_dim: 64
  sat_hidden: 128
  vertical_hidden: 32
  num_correspondences: 256
loss:
  beta: 100.0
train:
  global_batch: 8
  epochs: 25
  lr: 1.0e-4
  weight_decay: 0.0
  mixed_precision: "no"
eval:
  batch_size: 8
