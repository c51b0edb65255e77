# GS-FG^2, DReSS-D same-area, unknown orientation (paper Table 4; evaluate with --ransac off).
base: dressd_unknown_base.yaml
run:
  name: dressd_same_unknown_gs_fg2
data:
  area: same
model:
  height_mode: radial
loss:
  geometry: true
  semantic: true
  hard_negative: true
