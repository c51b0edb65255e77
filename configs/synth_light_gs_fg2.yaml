# The light GS-FG^2 (non-paper): per-cell MLP projectors instead of FG^2's descriptor projection.
# For quick CPU runs; shared settings in synth_fg2_base.yaml.
base: synth_gs_fg2.yaml
run:
  name: synth_light_gs_fg2
model:
  projector: mlp
