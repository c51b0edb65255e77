# DenseFlow against GS-DenseFlow (issue 13, paper App. B.6.3) on the synthetic demo preset, at the
# CPU sizes of synth_denseflow.yaml / synth_gs_denseflow.yaml (both DenseFlow's objective, the pose
# term from 62.5% of the steps), 2 seeds, 400 steps each, the configs' full RANSAC protocol (the
# paper evaluates DenseFlow with RANSAC). Differences are taken against DenseFlow (paired bootstrap
# over the test samples, seeds pooled). About 30 min on 2 CPU cores (docs/model.md "DenseFlow").
#   geosem study --config study_denseflow [--out DIR]     (docs/study.md)
name: denseflow
out_dir: runs/study_denseflow
seeds: [0, 1]
reference: denseflow
preset: demo  # the synthetic preset to train and evaluate on
max_steps: 400  # optimizer steps per run
overrides: [train.val_every=100, train.ckpt_every=100]
variants:
  - {name: denseflow, label: DenseFlow, config: synth_denseflow}
  - {name: gs_denseflow, label: GS-DenseFlow, config: synth_gs_denseflow}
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
