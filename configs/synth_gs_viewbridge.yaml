# GS-ViewBridge (paper App. B.6.2) at CPU size on the synthetic demo set: w = v * ell (not
# renormalised), the column mass gating the planar blocks and weighting sampling / alignment,
# the SimRefiner and the adaptive dustbin; geometry + semantic supervision + hard negatives.
# Shared CPU settings (and their departures from the paper) in synth_fg2_base.yaml.
base: synth_fg2_base.yaml
run:
  name: synth_gs_viewbridge
model:
  backend: viewbridge
  lifting: sample
  height_mode: radial_vertical
  refiner_hidden: 8
  refiner_scale: 0.1
  dustbin_hidden: 32
loss:
  geometry: true
  semantic: true
  hard_negative: true
