# Geo-FG^2: geometry supervision, radial-likelihood aggregation (w = l).
# The frozen-encoder regime: shared settings in synth_frozen_base.yaml.
base: synth_frozen_base.yaml
run:
  name: synth_frozen_geo_fg2
model:
  height_mode: radial
loss:
  geometry: true
  semantic: false
  hard_negative: false
