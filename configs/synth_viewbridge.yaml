# ViewBridge (arXiv 2508.10716, our reconstruction, docs/model.md "ViewBridge") at CPU size on the
# synthetic demo set: learned panorama cross-attention (one 64-wide block), the Surface Model's
# visibility gating the planar blocks, the SimRefiner and the adaptive dustbin; pose + InfoNCE
# only. Shared CPU settings (and their departures from the paper) in synth_fg2_base.yaml; the
# GS-ViewBridge counterpart is synth_gs_viewbridge.yaml.
base: synth_fg2_base.yaml
run:
  name: synth_viewbridge
model:
  backend: viewbridge
  viewbridge:
    variant: viewbridge
  lifting: viewbridge_cross_attention
  height_mode: learned_softmax
  fg2_blocks: 1
  refiner_hidden: 8
  refiner_scale: 0.1
  dustbin_hidden: 32
loss:
  geometry: false
  semantic: false
  hard_negative: false
