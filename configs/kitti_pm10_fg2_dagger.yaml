# FG^2-dagger, KITTI-CVL +-10 deg (paper Table 5): test1 = same-area, test2 = cross-area, --ransac off.
base: kitti_pm10_base.yaml
run:
  name: kitti_pm10_fg2_dagger
model:
  lifting: fg2_cross_attention  # FG2's learned BEV queries + deformable attention blocks
  height_mode: learned_softmax  # the blocks' own Linear(C, 1) softmax over the heights
loss:
  geometry: false
  semantic: false
  hard_negative: false
