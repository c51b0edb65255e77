# GS-FG^2: geometry + semantic supervision + same-class hard negatives.
# VIGOR cross-area, unknown orientation (paper Table 3); shared settings in the base file.
base: vigor_cross_unknown_fg2_base.yaml
run:
  name: vigor_cross_unknown_gs_fg2
model:
  height_mode: radial
loss:
  geometry: true
  semantic: true
  hard_negative: true
