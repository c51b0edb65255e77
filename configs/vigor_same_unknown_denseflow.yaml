# DenseFlow on VIGOR same-area, unknown orientation (paper Table 1); settings in
# vigor_cross_unknown_denseflow.yaml.
base: vigor_cross_unknown_denseflow.yaml
run:
  name: vigor_same_unknown_denseflow
data:
  area: same
  cities: []  # every city under data.root (NewYork, Seattle, SanFrancisco, Chicago)
