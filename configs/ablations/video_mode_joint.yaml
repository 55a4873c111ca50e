# overlays: stage3
# Gradient-isolation ablation: the action loss flows into the Video DiT too.
model:
  init_args:
    video_mode: joint
