# overlays: stage2
# Training-strategy ablation (paper Table 7, "w/o First Stage Training"): stage 2 from the
# LTX-Video weights instead of the stage-1 checkpoint. Overlay on configs/stage2.yaml. It writes
# under <default_root_dir>/stage2_without_stage1, so the full chain's `video_checkpoint: auto`
# never picks it up by mistake; the planner on it is `video_checkpoint: auto:stage2_without_stage1`.
stage: stage2_without_stage1
model:
  init_args:
    init_checkpoint: none
