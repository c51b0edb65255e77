# GS-FG^2: geometry + semantic supervision + same-class hard negatives.
# CPU version on the synthetic demo set; shared settings in synth_fg2_base.yaml.
base: synth_fg2_base.yaml
run:
  name: synth_gs_fg2
model:
  height_mode: radial
loss:
  geometry: true
  semantic: true
  hard_negative: true
