# ViewBridge (our reconstruction of arXiv 2508.10716, model.viewbridge.variant: viewbridge) against
# GS-ViewBridge (paper App. B.6.2) on the synthetic demo set, 3 seeds each, the configs' full
# RANSAC protocol: the paper's Table 1 comparison (ViewBridge -> GS-ViewBridge) at CPU size.
# Differences are taken against ViewBridge (paired bootstrap over the test samples, seeds pooled).
#   geosem study --config study_viewbridge [--out DIR]     (docs/study.md)
# CPU cost: 2-8 s a step each on the shared 2-core machine (unloaded / loaded; docs/model.md "ViewBridge"),
# i.e. several hours for the 6 runs.
name: viewbridge
out_dir: runs/study_viewbridge
seeds: [0, 1, 2]
reference: viewbridge
preset: demo  # the synthetic preset to train and evaluate on
max_steps: 1200  # optimizer steps per run (0 = the configs' own epochs)
overrides: [train.val_every=100, train.ckpt_every=100]
variants:
  - {name: viewbridge, label: ViewBridge, config: synth_viewbridge}
  - {name: gs_viewbridge, label: GS-ViewBridge, config: synth_gs_viewbridge}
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
