# overlays: stage3
# Control of the representation ablation (not a row of the paper): raw 16x16 pixel patches of the
# history frames instead of Video DiT latents (drivelaw.models.pixel_features). Nothing sits between
# camera and planner, so this row bounds what a learned representation can add on the same data
# and recipe; compare its feature-derangement penalty in `drivelaw test` with the video row's.
model:
  init_args:
    representation: pixels
    video_mode: frozen
    prompt_dropout: 0.0  # no prompt reaches raw pixels (stage3.yaml's prompt dropout is the Video DiT's)
    pixel_patch: 16
data:
  init_args:
    with_future_frames: false  # the frozen feature source never uses future frames: do not decode them
