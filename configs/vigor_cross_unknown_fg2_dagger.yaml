# FG^2-dagger: the reproduced FG^2 baseline (FG^2's cross-attention lifting and descriptor
# projection), no added supervision.
# VIGOR cross-area, unknown orientation (paper Table 3); shared settings in the base file.
base: vigor_cross_unknown_fg2_base.yaml
run:
  name: vigor_cross_unknown_fg2_dagger
model:
  lifting: fg2_cross_attention  # FG2's learned BEV queries + deformable attention blocks
  height_mode: learned_softmax  # the blocks' own Linear(C, 1) softmax over the heights
loss:
  geometry: false
  semantic: false
  hard_negative: false
