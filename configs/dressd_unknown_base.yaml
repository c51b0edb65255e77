# DReSS-D, unknown orientation (paper Appendix A.1, Table 4): the VIGOR training settings on a
# VIGOR-layout data set (docs/data.md states the assumption). Evaluate WITHOUT RANSAC, as the
# published DReSS-D comparison does: `geosem eval --checkpoint ... --ransac off`.
# Set data.root, model.encoder.path and, for cross-area, the city lists.
base: vigor_cross_unknown_fg2_base.yaml
data:
  dataset: dressd
  root: data/DReSS-D
  label_root: splits_new  # DReSS copies VIGOR's splits_new layout
  tile_zoom: 18  # zoom-18 tiles: m/px from each tile's latitude (or set data.mpp_override)
  train_cities: []  # REQUIRED for cross-area: the DReSS-D training cities
  test_cities: []  # REQUIRED for cross-area: the DReSS-D test cities
