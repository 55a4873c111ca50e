# overlays: stage3
# Representation ablation (paper Table 5, "BEV Features"): perspective features of a ResNet
# (transformers ResNetModel) instead of Video DiT latents; the feature source is frozen.
model:
  init_args:
    representation: image
    video_mode: frozen
    image_backbone: paper
    image_pretrained: null
