# overlays: stage3
# Training-strategy ablation (paper Table 7, "w/o Second Stage Training"): evaluate (or feed the
# planner with) the stage-1 checkpoint directly. Overlay on configs/stage3.yaml and set
# video_checkpoint to the stage-1 run's checkpoint.
model:
  init_args:
    video_checkpoint: outputs/stage1/checkpoints/last.ckpt
