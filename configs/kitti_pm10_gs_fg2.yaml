# GS-FG^2, KITTI-CVL +-10 deg (paper Table 5): test1 = same-area, test2 = cross-area, --ransac off.
base: kitti_pm10_base.yaml
run:
  name: kitti_pm10_gs_fg2
model:
  height_mode: radial
loss:
  geometry: true
  semantic: true
  hard_negative: true
