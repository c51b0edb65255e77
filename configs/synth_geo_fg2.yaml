# Geo-FG^2: geometry supervision, radial-likelihood aggregation (w = l).
# CPU version on the synthetic demo set; shared settings in synth_fg2_base.yaml.
base: synth_fg2_base.yaml
run:
  name: synth_geo_fg2
model:
  height_mode: radial
loss:
  geometry: true
  semantic: false
  hard_negative: false
