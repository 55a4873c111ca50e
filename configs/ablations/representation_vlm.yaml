# overlays: stage3
# Representation ablation (paper Table 5, "VLM Hidden State"): a LLaVA model's hidden states.
model:
  init_args:
    representation: vlm
    video_mode: frozen
    vlm_pretrained: null  # a local transformers LLaVA folder; random weights are refused off the tiny preset
data:
  init_args:
    with_future_frames: false  # the frozen feature source never uses future frames: do not decode them
