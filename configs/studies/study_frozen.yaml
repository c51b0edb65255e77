# The ablation in the frozen-encoder regime (issue 22; docs/study.md, "The frozen-encoder regime"):
# the paper's four variants (FG^2-dagger, Sem-FG^2, Geo-FG^2, GS-FG^2 as the paper formulates
# it), GS-FG^2 with the non-paper radial_normalised height weights, and GS-FG^2 on teacher-like
# targets; 3 seeds each, seed-major (a study stopped part-way holds every variant's
# first seed before any second one). Differences against FG^2-dagger (paired bootstrap over the
# same test samples, seeds pooled).
#   geosem study --config study_frozen --out runs/study_frozen      (docs/study.md)
# The first run pretrains the frozen encoder (model.encoder.pretrain_steps; cached in
# data_cache/encoders/cnn_circ_study) and every run fills / reuses the feature cache.
name: frozen
out_dir: runs/study_frozen
seeds: [0, 1, 2]
reference: fg2_dagger
contrasts: [gs_fg2 - geo_fg2, geo_fg2 - sem_fg2, gs_fg2_norm - gs_fg2, gs_fg2_tl - gs_fg2]
preset: study
max_steps: 0  # the configs' own length (synth_frozen_base.yaml: 1,000 steps)
variants:
  - {name: fg2_dagger, label: FG2-dagger, config: synth_frozen_fg2_dagger}
  - {name: gs_fg2, label: GS-FG2, config: synth_frozen_gs_fg2}
  - {name: geo_fg2, label: Geo-FG2, config: synth_frozen_geo_fg2}
  - {name: sem_fg2, label: Sem-FG2, config: synth_frozen_sem_fg2}
  - {name: gs_fg2_norm, label: GS-FG2 radial_normalised (non-paper), config: synth_frozen_gs_fg2,
     overrides: [model.height_mode=radial_normalised]}
  # No FG2-dagger teacher-like variant: FG2-dagger reads no target (no geometric or semantic
  # loss, a frozen self-supervised encoder), so on teacher-like targets it is the same run,
  # step for step (measured 2026-12-25: identical losses, grad norms and validation to step 600;
  # docs/study.md). GS-FG2 teacher-like is compared with FG2-dagger itself (the reference).
  - {name: gs_fg2_tl, label: GS-FG2 teacher-like, config: synth_frozen_gs_fg2,
     overrides: [data.synthetic_targets=teacher_like]}
eval:
  split: test
  ransac: both
  checkpoints: [last, best]
  overrides: [eval.max_samples=500]  # the configs' full RANSAC protocol on a fixed 500-sample subset
diagnose:
  split: val
  max_samples: 200
  checkpoints: [last, best]
  viz: 2
bootstrap:
  resamples: 2000
  seed: 0
