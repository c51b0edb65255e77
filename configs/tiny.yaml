# A training run of seconds on a CPU, for tests and smoke runs: the `tiny` synthetic preset
# (generated on first use) and a tiny GS-FG^2 (9x9x3 grid, one 32-wide planar block).
# The harness tests replace data and model by the test doubles with
# `data.dataset=toy model.backend=toy` (geosem/train/toy.py).
run:
  name: tiny
  out_dir: runs
  seed: 0
  device: cpu
data:
  dataset: vigor
  root: data_cache/synth_tiny/VIGOR
  synth_preset: tiny
  grd_size: [32, 64]
  sat_size: [32, 32]
  num_workers: 0
model:
  encoder: {name: cnn_small, channels: 16}
  grid: {n: 9, n_z: 3}
  planar_blocks: 1
  planar_dim: 32
  planar_heads: 2
  descriptor_dim: 16
  radial_bins: 8
  radial_hidden: 16
  vertical_hidden: 8
  sat_hidden: 16
  semantic_hidden: 8
  projector: mlp  # the light per-cell MLP projector (non-paper; paper: fg2), for CPU speed
  num_correspondences: 32
train:
  global_batch: 4
  max_steps: 6
  log_every: 2
  image_every: 3
  ckpt_every: 3
  keep_last: 2
  val_every: 3
  val_max_samples: 8
  progress: false
eval:
  batch_size: 4
  ransac_rounds: 2
  ransac_matches: 64
  ransac_hypotheses: 8
