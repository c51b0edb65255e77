# NON-PAPER variant of kitti_pm10_fg2_dagger.yaml: GeoSem's former KITTI setting, kept for comparison --
# the VIGOR grid (41 x 41 over +-35.5 m, heights +-10 m, a full grid around a front camera whose
# rear half never sees the image), ground 378 x 1246 (375 x 1242 rounded up to multiples of 14),
# 25 epochs. The paper configs use FG^2's KITTI geometry (kitti_pm10_base.yaml).
base: kitti_pm10_fg2_dagger.yaml
run:
  name: kitti_pm10_fg2_dagger_vigor_grid
data:
  grd_size: [378, 1246]
model:
  grid: {n: 41, extent: 35.5, n_z: 11, z_min: -10.0, z_max: 10.0, front_only: false}
train:
  epochs: 25
