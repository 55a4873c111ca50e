# overlays: stage3
# Frozen Video DiT: only the Action DiT trains (features can then come from feature shards).
model:
  init_args:
    video_mode: frozen
    # Cached features carry the prompts they were computed with, and the released trainer drops
    # prompts (stage3.yaml's 0.06) for the Video DiT it trains: none here.
    prompt_dropout: 0.0
