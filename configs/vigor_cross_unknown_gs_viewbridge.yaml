# GS-ViewBridge (paper App. B.6.2), VIGOR cross-area, unknown orientation (paper Table 1).
# Shares the GS-FG^2 settings (frozen DINOv2 ViT-L/14, 41 x 41 x 11 grid, six planar blocks,
# 64-bin radial head over 0-35 m, 128-d descriptors, 1024 Procrustes pairs, Adam 1e-4, batch 24,
# BF16 features) and adds ViewBridge's matching back end. Our choices where no public code
# exists (docs/model.md): FG2's descriptor projector as the satellite/ground projector, the
# SimRefiner and adaptive dustbin as defined in geosem/models/viewbridge.py.
# Set data.root and model.encoder.path before use (nothing is downloaded).
base: vigor_cross_unknown_gs_fg2.yaml
run:
  name: vigor_cross_unknown_gs_viewbridge
model:
  backend: viewbridge
  lifting: sample
  height_mode: radial_vertical  # w = v * ell, v normalised over the 11 heights, not renormalised
  vertical_hidden: 64
  refiner_hidden: 8
  refiner_scale: 0.1
  dustbin_hidden: 64
loss:
  beta: 100.0  # InfoNCE coefficient: 100 unknown orientation (1 known); pose (VCE) coefficient 1
  geometry: true
  semantic: true
  hard_negative: true
  lambda_g: 1.0
  lambda_s: 1.0
  lambda_h: 1.0
  hn_topk: 32
  hn_radius_cells: 1
  hn_min_confidence: 0.5
