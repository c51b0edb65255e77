# Sem-FG^2: semantic supervision with uniform height aggregation.
# CPU version on the synthetic demo set; shared settings in synth_fg2_base.yaml.
base: synth_fg2_base.yaml
run:
  name: synth_sem_fg2
model:
  height_mode: uniform
loss:
  geometry: false
  semantic: true
  hard_negative: false
