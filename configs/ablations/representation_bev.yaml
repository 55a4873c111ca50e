# overlays: stage3
# Representation ablation (paper Table 5, "BEV Features"): perspective features of a ResNet
# (transformers ResNetModel) instead of Video DiT latents; the feature source is frozen.
model:
  init_args:
    representation: image
    video_mode: frozen
    prompt_dropout: 0.0  # no prompt reaches a ResNet (stage3.yaml's prompt dropout is the Video DiT's)
    # image_pretrained (a local transformers ResNet folder; paper: BEVFormer's ResNet-101) stays unset (null, the default): give it as
    # --model.init_args.image_pretrained=DIR; random weights are refused off the tiny preset
data:
  init_args:
    with_future_frames: false  # the frozen feature source never uses future frames: do not decode them
