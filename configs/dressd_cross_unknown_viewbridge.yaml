# ViewBridge (arXiv 2508.10716; no public code: our reconstruction, docs/model.md "ViewBridge"),
# DReSS-D cross-area, unknown orientation (Table 4; evaluate with --ransac off).
# FG^2-dagger's training settings of dressd_cross_unknown_fg2_dagger.yaml (frozen DINOv2 ViT-L/14, 41 x 41 x 11 grid,
# FG2's descriptor projection, 1024 Procrustes pairs, Adam 1e-4, batch 24, BF16 features) with
# ViewBridge's ground branch (learned panorama cross-attention + Surface Model + six planar
# context blocks) and matching back end (SimRefiner, adaptive dustbin).
# Set data.root and model.encoder.path before use (nothing is downloaded).
base: dressd_cross_unknown_fg2_dagger.yaml
run:
  name: dressd_cross_unknown_viewbridge
model:
  backend: viewbridge
  viewbridge:
    variant: viewbridge  # ViewBridge as published (our reconstruction, docs/model.md "ViewBridge")
    surface_samples: 16
    surface_margin_m: 0.5
    surface_temperature_m: 0.25
  lifting: viewbridge_cross_attention  # learned panorama cross-attention, then the planar context blocks
  height_mode: learned_softmax  # the cross-attention's height softmax v = the Surface Model's height distribution
  fg2_blocks: 1  # our choice: one deformable cross-attention block (the six planar blocks give the context)
  refiner_hidden: 8
  refiner_scale: 0.1
  dustbin_hidden: 64
loss:  # ViewBridge: pose (VCE) loss + InfoNCE only, no GeoSem supervision
  geometry: false
  semantic: false
  hard_negative: false
