# The paper's ablation (Table 3) on synthetic data, and what issue 9 asks beside it:
# FG^2-dagger, Sem-FG^2, Geo-FG^2, GS-FG^2 (the paper's formulation), GS-FG^2 with each non-paper
# fix (radial_normalised, learned_radial_gate, camera-anchored height target), the old min-pool
# depth target, the camera-centred VCE (issue 17), and the four paper variants on teacher-like
# targets. 3 seeds each; runs go seed-major, so a study stopped part-way holds every variant's
# first seed before any second one. Differences are taken against FG^2-dagger (paired bootstrap
# over the same test samples, seeds pooled); any other pair: `geosem compare`.
#   geosem study --config study_ablation --out /work/studies/ablation     (docs/study.md)
# Data: the `study` preset (1,600 training panoramas; docs/synthetic.md). Length: 1,200 steps
# of batch 8 (6 epochs). Evaluation: a fixed 500-sample subset of the 2,000 cross-area test
# panoramas (eval.max_samples, the same samples for every run), both RANSAC modes at the full
# protocol, last and best checkpoints; diagnostic on the first 200 validation samples.
name: ablation
out_dir: runs/study_ablation
seeds: [0, 1, 2]
reference: fg2_dagger
# further paired differences (A - B): the paper's order GS < Geo, each GS-FG2 fix and the VCE frame
# against its own base, teacher-like against exact targets
contrasts: [gs_fg2 - geo_fg2, gs_fg2_norm - gs_fg2, gs_fg2_gate - gs_fg2, gs_fg2_anchor - gs_fg2,
            gs_fg2_minpool - gs_fg2, gs_fg2_vce_camera - gs_fg2, fg2_dagger_vce_camera - fg2_dagger,
            gs_fg2_tl - gs_fg2, fg2_dagger_tl - fg2_dagger, gs_fg2_tl - fg2_dagger_tl]
preset: study  # the synthetic preset to train and evaluate on
max_steps: 1200  # optimizer steps per run (0 = the configs' own epochs)
overrides: [train.val_every=100, train.ckpt_every=100, train.val_max_samples=128]
variants:
  - {name: fg2_dagger, label: FG2-dagger, config: synth_fg2_dagger}
  - {name: gs_fg2, label: GS-FG2, config: synth_gs_fg2}
  - {name: geo_fg2, label: Geo-FG2, config: synth_geo_fg2}
  - {name: sem_fg2, label: Sem-FG2, config: synth_sem_fg2}
  - {name: gs_fg2_norm, label: GS-FG2 radial_normalised (non-paper), config: synth_gs_fg2,
     overrides: [model.height_mode=radial_normalised]}
  - {name: gs_fg2_gate, label: GS-FG2 learned_radial_gate (non-paper), config: synth_gs_fg2,
     overrides: [model.height_mode=learned_radial_gate]}
  - {name: gs_fg2_anchor, label: GS-FG2 camera-anchored height (non-paper), config: synth_gs_fg2,
     overrides: [loss.height_target=camera_anchored]}
  - {name: gs_fg2_minpool, label: GS-FG2 min-pool depth target, config: synth_gs_fg2,
     overrides: [loss.depth_target=minpool_hat]}
  - {name: gs_fg2_vce_camera, label: GS-FG2 VCE camera (non-paper), config: synth_gs_fg2,
     overrides: [loss.vce_frame=camera]}
  - {name: fg2_dagger_vce_camera, label: FG2-dagger VCE camera (non-paper), config: synth_fg2_dagger,
     overrides: [loss.vce_frame=camera]}
  - {name: fg2_dagger_tl, label: FG2-dagger teacher-like, config: synth_fg2_dagger,
     overrides: [data.synthetic_targets=teacher_like]}
  - {name: sem_fg2_tl, label: Sem-FG2 teacher-like, config: synth_sem_fg2,
     overrides: [data.synthetic_targets=teacher_like]}
  - {name: geo_fg2_tl, label: Geo-FG2 teacher-like, config: synth_geo_fg2,
     overrides: [data.synthetic_targets=teacher_like]}
  - {name: gs_fg2_tl, label: GS-FG2 teacher-like, config: synth_gs_fg2,
     overrides: [data.synthetic_targets=teacher_like]}
eval:
  split: test
  ransac: both
  checkpoints: [last, best]
  overrides: [eval.max_samples=500]  # the configs' full RANSAC protocol (20 rounds x 8192 matches x 100 hypotheses)
diagnose:
  split: val
  max_samples: 200
  checkpoints: [last, best]
  viz: 2
bootstrap:
  resamples: 2000
  seed: 0
