# overlays: stage3
# Denoise-step ablation (paper Table 6): Video DiT features at denoise step t=1 of the schedule.
model:
  init_args:
    denoise_step: 1
