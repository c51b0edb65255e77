# GS-DenseFlow (paper App. B.6.3) on VIGOR cross-area, unknown orientation (Table 1 row
# "GS-DenseFlow"): vigor_cross_unknown_denseflow.yaml with model.denseflow.geosem: DenseFlow's
# 64 x 64 BEV lifted at 11 query heights (GeoSem's choice: B.6.3 names no grid), j = ell v,
# w = j / max(sum_k j, 1e-6), the mass sum_k j weighting the pose confidence, the semantic head
# 256 -> 64 -> 3 on the correlated maps, hard negatives from the level-0 correlation, geometry /
# semantic / hard-negative terms at unit weight. Needs the teachers' targets (geosem targets).
base: vigor_cross_unknown_denseflow.yaml
run:
  name: vigor_cross_unknown_gs_denseflow
model:
  grid: {n: 64, extent: 35.5, n_z: 11, z_min: -10.0, z_max: 10.0}
  radial_bins: 64
  radial_max_m: 35.0
  semantic_hidden: 64
  denseflow:
    geosem: true
loss:
  geometry: true
  semantic: true
  hard_negative: true
  lambda_g: 1.0
  lambda_s: 1.0
  lambda_h: 1.0
