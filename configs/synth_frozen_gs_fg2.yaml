# GS-FG^2: geometry + semantic supervision + same-class hard negatives.
# The frozen-encoder regime: shared settings in synth_frozen_base.yaml.
base: synth_frozen_base.yaml
run:
  name: synth_frozen_gs_fg2
model:
  height_mode: radial
loss:
  geometry: true
  semantic: true
  hard_negative: true
