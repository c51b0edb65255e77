# GS-FG^2 at CPU size on the synthetic DReSS-D-layout set (`geosem synth --datasets dressd`,
# docs/synthetic.md): the eight DReSS cities at their latitudes, zoom-18 tiles of 224 reference
# pixels (83-123 m), splits_new labels; read exactly as dressd_unknown_base.yaml reads DReSS-D
# (tile_zoom 18, tile_ref_px 224, DReSS's city lists). Model and training: synth_gs_fg2.yaml's CPU
# settings (their departures from the paper in synth_fg2_base.yaml); evaluate with --ransac off
# as the DReSS-D comparison does.
base: synth_gs_fg2.yaml
run:
  name: synth_dressd_gs_fg2
data:
  dataset: dressd
  synth_preset: tiny  # generated on first use under the root's parent (DReSS-D only)
  root: data_cache/synth_${data.synth_preset}_dressd/DReSS-D
  label_root: splits_new
  tile_zoom: 18
  tile_ref_px: 224
  area: cross
  cities: [Chicago, Johannesburg, London, Rio, Sydney, Taipei, Tokyo, Vancouver]
  train_cities: [Chicago, London, Sydney, Tokyo]
  test_cities: [Johannesburg, Rio, Taipei, Vancouver]
