# Sem-FG^2: semantic supervision with uniform height aggregation.
# The frozen-encoder regime: shared settings in synth_frozen_base.yaml.
base: synth_frozen_base.yaml
run:
  name: synth_frozen_sem_fg2
model:
  height_mode: uniform
loss:
  geometry: false
  semantic: true
  hard_negative: false
