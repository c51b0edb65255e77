# FG^2-dagger (reproduced baseline), VIGOR same-area, unknown orientation.
base: vigor_cross_unknown_fg2_dagger.yaml
run:
  name: vigor_same_unknown_fg2_dagger
data:
  area: same
  cities: []
