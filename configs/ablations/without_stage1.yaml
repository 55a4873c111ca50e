# overlays: stage2
# Training-strategy ablation (paper Table 7, "w/o First Stage Training"): stage 2 from the
# LTX-Video weights instead of the stage-1 checkpoint. Overlay on configs/stage2.yaml.
model:
  init_args:
    init_checkpoint: none
