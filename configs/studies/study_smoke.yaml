# Study smoke run (a few minutes on 2 CPU cores): GS-FG^2 against FG^2-dagger on the `tiny`
# synthetic preset, 2 seeds, 30 steps, reduced RANSAC. It checks that the study machinery runs
# end to end; its numbers mean nothing. `geosem study --config study_smoke` (docs/study.md).
name: smoke
out_dir: runs/study_smoke
seeds: [0, 1]
reference: fg2_dagger
contrasts: [fg2_dagger - gs_fg2]  # a further pair (here the reverse of the reference's: checks the sign)
max_steps: 30  # train.max_steps of every variant
overrides: [train.val_every=10, train.ckpt_every=10, train.progress=false]
variants:
  - name: fg2_dagger
    label: FG2-dagger
    config: tiny
    overrides: [model.height_mode=learned_softmax, loss.geometry=false, loss.semantic=false,
                loss.hard_negative=false]
  - name: gs_fg2
    label: GS-FG2
    config: tiny
eval:
  split: test
  ransac: both
  checkpoints: [last, best]
  overrides: [eval.ransac_rounds=2, eval.ransac_matches=64, eval.ransac_hypotheses=8]
diagnose:
  split: val
  checkpoints: [best]
  viz: 1
