# DReSS-D, unknown orientation (paper Appendix A.1, Table 4): the VIGOR training settings on a
# VIGOR-layout data set (docs/data.md "DReSS-D" states the assumptions). Evaluate WITHOUT RANSAC, as the
# published DReSS-D comparison does: `geosem eval --checkpoint ... --ransac off`.
# Set data.root and model.encoder.path (nothing is downloaded); check the root first with
#   geosem check-data --config dressd_same_unknown_gs_fg2 data.root=/path/to/DReSS-D
base: vigor_cross_unknown_fg2_base.yaml
data:
  dataset: dressd
  root: data/DReSS-D
  label_root: splits_new  # DReSS copies VIGOR's splits_new layout
  # tiles: 224 px (DReSS's code: "224 is the origin size of reference") of zoom-18 Web-Mercator
  # pixels, 156543.03392 cos(lat) / 2^18 m each at the tile's latitude: a tile covers 83 m (London)
  # to 123 m (Rio), not the 71 m ground grid; label offsets in 224-px units (docs/data.md)
  tile_zoom: 18
  tile_ref_px: 224
  # city lists of DReSS's public code (SummerpanKing/DReSS auxgeo/dataset/skymap.py): same-area all
  # eight cities, cross-area Chicago / London / Sydney / Tokyo -> Johannesburg / Rio / Taipei / Vancouver
  cities: [Chicago, Johannesburg, London, Rio, Sydney, Taipei, Tokyo, Vancouver]
  train_cities: [Chicago, London, Sydney, Tokyo]
  test_cities: [Johannesburg, Rio, Taipei, Vancouver]
