# loss.vce_frame (issue 17) on synthetic data: FG^2's VCE around the tile centre (the default,
# the paper's base objective) against the non-paper VCE around the camera, for GS-FG^2 and
# FG^2-dagger, 3 seeds each, the configs' full RANSAC protocol. Differences are taken against
# GS-FG^2 with tile_centre (paired bootstrap over the test samples, seeds pooled); the
# orientation figures (ori_mean_deg, ori_median_deg) are the ones the choice is about.
#   geosem study --config study_vce_frame [--out DIR]     (docs/study.md)
name: vce_frame
out_dir: runs/study_vce_frame
seeds: [0, 1, 2]
reference: gs_fg2_tile_centre
preset: demo  # the synthetic preset to train and evaluate on
max_steps: 1200  # optimizer steps per run (0 = the configs' own epochs)
overrides: [train.val_every=100, train.ckpt_every=100]
variants:
  - {name: gs_fg2_tile_centre, label: GS-FG2 (VCE tile centre), config: synth_gs_fg2,
     overrides: [loss.vce_frame=tile_centre]}
  - {name: gs_fg2_camera, label: GS-FG2 (VCE camera), config: synth_gs_fg2, overrides: [loss.vce_frame=camera]}
  - {name: fg2_dagger_tile_centre, label: FG2-dagger (VCE tile centre), config: synth_fg2_dagger,
     overrides: [loss.vce_frame=tile_centre]}
  - {name: fg2_dagger_camera, label: FG2-dagger (VCE camera), config: synth_fg2_dagger,
     overrides: [loss.vce_frame=camera]}
eval:
  split: test
  ransac: both
  checkpoints: [last, best]
  overrides: []
diagnose:
  split: val
  checkpoints: [best]
  viz: 1
bootstrap:
  resamples: 2000
  seed: 0
