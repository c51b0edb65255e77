# Geo-FG^2: geometry supervision, radial-likelihood aggregation (w = l).
# VIGOR cross-area, unknown orientation (paper Table 3); shared settings in the base file.
base: vigor_cross_unknown_fg2_base.yaml
run:
  name: vigor_cross_unknown_geo_fg2
model:
  height_mode: radial
loss:
  geometry: true
  semantic: false
  hard_negative: false
