# GS-FG^2 at CPU size on the synthetic KITTI set (docs/synthetic.md, KITTI layout) with FG^2's KITTI
# geometry at CPU resolution (kitti_pm10_base.yaml): the front half-grid over 99 m (21 columns over
# +-49.5 m, the 11 rows in front of the camera), 11 heights over +-12.5 m, heading-up tiles with
# +-20 m / +-10 deg noise, beta 1. Model and training: synth_gs_fg2.yaml's CPU settings (departures
# from the paper in synth_fg2_base.yaml). Evaluate with --split test1 / test2 --ransac off.
base: synth_gs_fg2.yaml
run:
  name: synth_kitti_gs_fg2
data:
  dataset: kitti
  synth_preset: demo
  root: data_cache/synth_${data.synth_preset}/KITTI
  shift_range_m: 20.0
  rot_range_deg: 10.0
  kitti_tile: heading_up
  grd_size: [96, 320]  # the demo preset's pinhole images -> 12 x 40 cnn_small features
  sat_size: [128, 128]
model:
  grid: {n: 21, extent: 49.5, n_z: 11, z_min: -12.5, z_max: 12.5, front_only: true}
loss:
  beta: 1.0
