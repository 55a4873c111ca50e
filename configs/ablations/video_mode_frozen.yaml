# overlays: stage3
# Frozen Video DiT: only the Action DiT trains (features can then come from feature shards).
model:
  init_args:
    video_mode: frozen
