# Denoise-step ablation (paper Table 6): the planner on Video DiT features taken at denoise step
# 1, 5 or 10 of the schedule the official code reads its features from (10 linear-quadratic
# steps, unshifted: sigma 1.0 / 0.98 / 0.347; configs/ablations/denoise_step_*.yaml hold the same). Stage 3 on the stage-2 checkpoint that
# `video_checkpoint: auto` finds under outputs/stage2 (train stages 1 and 2 first).
#   wandb sweep sweeps/denoise_step.yaml && wandb agent ENTITY/PROJECT/SWEEP_ID   (from the repo root)
#   drivelaw sweep sweeps/denoise_step.yaml                                      (offline, no server)
#   drivelaw sweep sweeps/denoise_step.yaml --extra-config configs/tiny.yaml     (CPU, tiny models)
name: denoise_step
project: drivelaw  # the stage configs' WandbLogger project: `wandb sweep` creates the sweep where its runs log
method: grid
metric:
  name: test/l2_uniad_3s  # L2 at 3 s (UniAD: the error at t), the convention of the paper's nuScenes table
  goal: minimize
parameters:
  model.init_args.denoise_step:
    values: [1, 5, 10]
  model.init_args.sampling_steps:
    value: 10
  model.init_args.sampling_schedule:
    value: linear_quadratic
command:
  - ${env}
  - drivelaw
  - fit
  - --config
  - configs/stage3.yaml
  - --test_after_fit=true
  - ${args}
