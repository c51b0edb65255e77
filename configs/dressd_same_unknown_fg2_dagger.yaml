# FG^2-dagger, DReSS-D same-area, unknown orientation (paper Table 4; evaluate with --ransac off).
base: dressd_unknown_base.yaml
run:
  name: dressd_same_unknown_fg2_dagger
data:
  area: same
model:
  lifting: fg2_cross_attention  # FG2's learned BEV queries + deformable attention blocks
  height_mode: learned_softmax  # the blocks' own Linear(C, 1) softmax over the heights
loss:
  geometry: false
  semantic: false
  hard_negative: false
