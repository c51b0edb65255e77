# KITTI-CVL with +-10 deg orientation noise (paper Appendix A.2, Table 5): train on
# train_files.txt, evaluate same-area on test1 and cross-area on test2, WITHOUT RANSAC:
#   geosem eval --checkpoint ... --split test1 --ransac off   (and --split test2)
# heading_up reproduces the reference protocol (tile rotated so the noisy heading points up,
# camera-GPS shift, +-20 m shift noise); beta = 1 since the orientation is known up to +-10 deg.
# Geometry, input size and epochs are FG^2's KITTI code's (vita-epfl/FG2 config.ini [KITTI],
# kitti_train_test.py, models/model_kitti.py; the paper's Table 5 base is published FG^2 trained
# that way): a 99 m grid (41 columns over +-49.5 m, pitch 2.475 m), the front half-grid only
# (21 rows from 49.5 m ahead to the camera row; FG2's create_metric_grid(only_front=True)),
# 11 heights over +-12.5 m (grid_size_v 25), ground 364 x 1232 (26 x 88 DINOv2 tokens),
# satellite 504 px, up to 100 epochs. The former GeoSem KITTI setting (VIGOR grid, 378 x 1246,
# 25 epochs) is kitti_pm10_{fg2_dagger,gs_fg2}_vigor_grid.yaml (non-paper).
base: vigor_cross_unknown_fg2_base.yaml
data:
  dataset: kitti
  root: data/KITTI
  shift_range_m: 20.0
  rot_range_deg: 10.0
  kitti_tile: heading_up
  grd_size: [364, 1232]  # FG2's KITTI ground_image_size: 375 x 1242 resized (K scaled with it)
  sat_size: [504, 504]  # FG2's satellite_image_size (512 px satmap; FG2 centre-crops, GeoSem resizes)
model:
  grid: {n: 41, extent: 49.5, n_z: 11, z_min: -12.5, z_max: 12.5, front_only: true}
loss:
  beta: 1.0
  vce_frame: tile_centre  # FG^2's VCE: virtual points around the tile centre (B.6.1)
train:
  epochs: 100  # FG2's KITTI loop: range(epoch_to_resume, 100)
