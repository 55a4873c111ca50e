# overlays: stage3
# Representation ablation (paper Table 5, "VLM Hidden State"): a VLM's hidden states: Qwen2.5-VL as
# in the paper (ReCogDrive's VLM) or LLaVA; the family is read from the folder's config.json.
model:
  init_args:
    representation: vlm
    video_mode: frozen
    prompt_dropout: 0.0  # the VLM reads no drivelaw prompt (stage3.yaml's prompt dropout is the Video DiT's)
    vlm: tiny-qwen2.5-vl  # the random CPU stand-in (used only without vlm_pretrained under the tiny preset)
    # vlm_pretrained (a local transformers Qwen2.5-VL or LLaVA folder) stays unset (null, the default): give it as
    # --model.init_args.vlm_pretrained=DIR; random weights are refused off the tiny preset
data:
  init_args:
    with_future_frames: false  # the frozen feature source never uses future frames: do not decode them
