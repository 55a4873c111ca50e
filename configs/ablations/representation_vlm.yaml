# overlays: stage3
# Representation ablation (paper Table 5, "VLM Hidden State"): a LLaVA model's hidden states.
model:
  init_args:
    representation: vlm
    video_mode: frozen
    vlm: tiny  # set vlm_pretrained to a local LLaVA folder for real runs
    vlm_pretrained: null
