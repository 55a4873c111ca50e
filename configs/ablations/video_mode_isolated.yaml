# overlays: stage3
# Gradient isolation (the paper's stage 3, sec. 3.4): the default, written out for sweeps.
model:
  init_args:
    video_mode: isolated
