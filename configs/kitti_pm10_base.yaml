# KITTI-CVL with +-10 deg orientation noise (paper Appendix A.2, Table 5): train on
# train_files.txt, evaluate same-area on test1 and cross-area on test2, WITHOUT RANSAC:
#   geosem eval --checkpoint ... --split test1 --ransac off   (and --split test2)
# heading_up reproduces the reference protocol (tile rotated so the noisy heading points up,
# camera-GPS shift, +-20 m shift noise); beta = 1 since the orientation is known up to +-10 deg.
# The paper does not state the KITTI epochs: the VIGOR value is kept.
base: vigor_cross_unknown_fg2_base.yaml
data:
  dataset: kitti
  root: data/KITTI
  shift_range_m: 20.0
  rot_range_deg: 10.0
  kitti_tile: heading_up
  grd_size: [378, 1246]  # 375 x 1242 rounded up to multiples of the ViT patch (14)
  sat_size: [504, 504]  # 512 rounded down to a multiple of 14
loss:
  beta: 1.0
  vce_frame: tile_centre  # FG^2's VCE: virtual points around the tile centre (B.6.1)
