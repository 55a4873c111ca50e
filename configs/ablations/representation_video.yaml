# overlays: stage3
# Representation ablation (paper Table 5, "Video Latents"): the default, written out for sweeps.
model:
  init_args:
    representation: video
