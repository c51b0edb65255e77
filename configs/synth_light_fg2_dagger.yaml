# The light FG^2-dagger stand-in (before issue 12; non-paper): single sampling with a learned
# height softmax (height_mode learned_softmax), per-cell MLP projectors. For quick CPU runs.
base: synth_fg2_base.yaml
run:
  name: synth_light_fg2_dagger
model:
  lifting: sample
  height_mode: learned_softmax
  projector: mlp
loss:
  geometry: false
  semantic: false
  hard_negative: false
