# GS-DenseFlow (paper App. B.6.3) on VIGOR cross-area, unknown orientation (Table 1 row
# "GS-DenseFlow"): vigor_cross_unknown_denseflow.yaml with model.denseflow.geosem: DenseFlow's
# 64 x 64 BEV lifted at 11 query heights of GeoSem's metric grid (+-35.5 m for every city, extent: grid:
# the geometry / semantic / hard-negative targets are defined on it; B.6.3 names no grid), j = ell v,
# w = j / max(sum_k j, 1e-6), the mass sum_k j weighting the pose confidence, the semantic head
# 256 -> 64 -> 3 on the correlated maps, hard negatives from the level-0 correlation, geometry /
# semantic / hard-negative terms at unit weight, DenseFlow's objective otherwise (convex upsampling,
# c^2 least squares, projected loss cells). Protocol: the paper's shared one (App. B.5, "implementation-
# specific departures are described below", and B.6.3 departs only in the objective): Adam 1e-4,
# 25 epochs, global batch 24, BF16 features, seed 0; gradient clip 1.0 as DenseFlow's. ResNets from
# ImageNet as DenseFlow (model.denseflow.weights_path REQUIRED). Needs the teachers' targets.
base: vigor_cross_unknown_denseflow.yaml
run:
  name: vigor_cross_unknown_gs_denseflow
train:  # the shared protocol (App. B.5), not DenseFlow's
  protocol: shared
  lr: 1.0e-4
  weight_decay: 0.0
  onecycle_steps: 0
  global_batch: 24
  epochs: 25
  mixed_precision: bf16
model:
  grid: {n: 64, extent: 35.5, n_z: 11, z_min: -10.0, z_max: 10.0}
  radial_bins: 64
  radial_max_m: 35.0
  semantic_hidden: 64
  denseflow:
    geosem: true
    extent: grid  # GeoSem's metric query grid
loss:
  geometry: true
  semantic: true
  hard_negative: true
  lambda_g: 1.0
  lambda_s: 1.0
  lambda_h: 1.0
