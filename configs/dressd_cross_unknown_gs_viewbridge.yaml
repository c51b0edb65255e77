# GS-ViewBridge (paper App. B.6.2), DReSS-D cross-area, unknown orientation (paper Table 4;
# evaluate with --ransac off, as ViewBridge reports DReSS-D).
# The GS-FG^2 settings of dressd_cross_unknown_gs_fg2.yaml plus ViewBridge's matching back end
# (docs/model.md, "GS-ViewBridge").
base: dressd_cross_unknown_gs_fg2.yaml
run:
  name: dressd_cross_unknown_gs_viewbridge
model:
  backend: viewbridge
  lifting: sample
  height_mode: radial_vertical  # w = v * ell, v normalised over the 11 heights, not renormalised
