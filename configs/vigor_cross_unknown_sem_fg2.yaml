# Sem-FG^2: semantic supervision with uniform height aggregation.
# VIGOR cross-area, unknown orientation (paper Table 3); shared settings in the base file.
base: vigor_cross_unknown_fg2_base.yaml
run:
  name: vigor_cross_unknown_sem_fg2
model:
  height_mode: uniform
loss:
  geometry: false
  semantic: true
  hard_negative: false
