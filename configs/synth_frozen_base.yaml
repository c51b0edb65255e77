# The frozen-encoder regime of the synthetic benchmark (issue 22; measured in docs/study.md,
# "The frozen-encoder regime"). As in the paper, the features come from a frozen pretrained
# encoder that the localisation loss never trains (there DINOv2; here a small roll-equivariant
# CNN, `cnn_circ`, pretrained once by `geosem pretrain-encoder` on the training cities only,
# self-supervised: no label, none of GeoSem's targets). Its features are cached per image
# (model.encoder.cache), so a step runs only the trainable parts, and every panorama roll of
# the unknown-orientation augmentation is served exactly from 8 cached sub-column offsets.
# Departures from synth_fg2_base.yaml: the `study` preset (1,600 training panoramas), 128 x 256
# panoramas -> 16 x 32 features (4x finer than 8 x 16), 168-px tiles -> 21 x 21 features (one per
# BEV cell), Adam 1e-3 with 50 warm-up steps and a cosine decay (non-paper: paper 1e-4 constant;
# docs/study.md measures 1e-3 against 3e-4: FG2-dagger 5.5 vs 7.0 m validation median at step 800).
base: synth_fg2_base.yaml
data:
  synth_preset: study
  grd_size: [128, 256]
  sat_size: [168, 168]
model:
  encoder:
    name: cnn_circ
    channels: 64
    trainable: false
    path: data_cache/encoders/cnn_circ_study  # written by the first run (pretrain_steps), then reused
    pretrain_steps: 800
    pretrain_batch: 8
    cache: true
    cache_dir: data_cache/features
train:
  max_steps: 1000
  lr: 1.0e-3
  lr_schedule: cosine
  warmup_steps: 50
  log_every: 25
  val_every: 200
  val_max_samples: 128
  ckpt_every: 200
