# overlays: stage3
# Training-strategy ablation (paper Table 7, "w/o Second Stage Training"): evaluate (or feed the
# planner with) the stage-1 checkpoint directly: the newest stage-1 checkpoint under the same
# output root (or set video_checkpoint to a path). Overlay on configs/stage3.yaml.
model:
  init_args:
    video_checkpoint: auto:stage1
