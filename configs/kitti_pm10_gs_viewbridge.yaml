# GS-ViewBridge (paper App. B.6.2), KITTI-CVL +-10 deg (paper Table 5; test1 same-area,
# test2 cross-area, --ransac off). B.6.2 gives the loss coefficients for VIGOR and DReSS-D only;
# KITTI keeps the GS-FG^2 KITTI config's beta 1 (orientation known up to +-10 deg): our choice.
# The GS-FG^2 settings of kitti_pm10_gs_fg2.yaml plus ViewBridge's matching back end
# (docs/model.md, "GS-ViewBridge").
base: kitti_pm10_gs_fg2.yaml
run:
  name: kitti_pm10_gs_viewbridge
model:
  backend: viewbridge
  lifting: sample
  height_mode: radial_vertical  # w = v * ell, v normalised over the 11 heights, not renormalised
