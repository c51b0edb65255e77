# A training run of seconds on a CPU, for tests and smoke runs (the `tiny` synthetic preset).
# The harness tests replace the data and the model by the test doubles with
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
  grd_size: [64, 128]
  sat_size: [64, 64]
  num_workers: 0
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
