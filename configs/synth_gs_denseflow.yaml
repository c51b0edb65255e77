# GS-DenseFlow (paper App. B.6.3; model.denseflow.geosem: true) at CPU size on the synthetic demo set:
# synth_denseflow.yaml with the 21 x 21 x 11 query grid, GeoSem's radial head (64 bins), the vertical
# head, the semantic head on the correlated maps and the geometry / semantic / hard-negative terms at
# unit weight, on GeoSem's metric grid (extent: grid). CPU departures: those of synth_denseflow.yaml
# (random init among them).
base: synth_denseflow.yaml
run:
  name: synth_gs_denseflow
model:
  grid: {n: 21, extent: 35.5, n_z: 11, z_min: -10.0, z_max: 10.0}
  radial_bins: 64
  radial_max_m: 35.0
  radial_hidden: 64
  vertical_hidden: 32
  semantic_hidden: 64
  denseflow:
    geosem: true
    extent: grid
loss:
  geometry: true
  semantic: true
  hard_negative: true
  lambda_g: 1.0
  lambda_s: 1.0
  lambda_h: 1.0
