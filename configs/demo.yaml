# `geosem demo` / `make demo`: a small GS-FG^2 trained for a few minutes on the `demo`
# synthetic set (generated on first use) on a CPU. Sizes are chosen so that the trained model
# clearly beats the no-learning baseline within the time; see docs/training.md.
run:
  name: demo
  out_dir: runs
  seed: 0
  device: auto
data:
  dataset: vigor
  root: data_cache/synth_demo/VIGOR
  synth_preset: demo
  orientation: unknown
  grd_size: [64, 128]
  sat_size: [64, 64]
  num_workers: 1
model:
  encoder: {name: cnn_small, channels: 32, trainable: true}  # a random frozen CNN is a weak extractor
  # NON-PAPER (paper: radial, w = l): the height weights normalised over each column,
  # w = l / max(sum_k l, 0.01). The study (docs/study.md) measured it best of the GS-FG2 variants
  # on the synthetic benchmark; `geosem demo model.height_mode=radial` trains the paper's.
  height_mode: radial_normalised
  grid: {n: 17, n_z: 5}
  planar_blocks: 1
  planar_dim: 64
  planar_heads: 2
  descriptor_dim: 32
  radial_bins: 16
  radial_hidden: 32
  vertical_hidden: 16
  sat_hidden: 64
  semantic_hidden: 16
  projector: mlp  # the light per-cell MLP projector (non-paper; paper: fg2), for CPU speed
  num_correspondences: 256
train:
  global_batch: 8
  max_steps: 600  # about 0.4 s per step on 2 idle cores
  lr: 1.0e-3
  lr_schedule: cosine
  warmup_steps: 20
  log_every: 10
  image_every: 150
  ckpt_every: 150
  keep_last: 2
  val_every: 150
  val_max_samples: 64
eval:
  batch_size: 16
  ransac_rounds: 5
  ransac_matches: 1024
  ransac_hypotheses: 32
