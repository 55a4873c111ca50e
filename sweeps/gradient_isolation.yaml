# Gradient-isolation ablation (no paper table; the introduction's "avoids gradient interference
# between the video generator and the planner", sec. 4.1's "updating both the Video DiT and the
# Planning DiT"): the Video DiT frozen, trained on its own video
# loss with the action loss kept out of it (isolated, the paper's stage 3), trained jointly
# with the action loss flowing into it, or trained on the action loss alone (the released
# code's stage 3: configs/ablations/video_mode_official.yaml).
name: gradient_isolation
project: drivelaw  # the stage configs' WandbLogger project: `wandb sweep` creates the sweep where its runs log
method: grid
metric:
  name: test/l2_uniad_3s  # L2 at 3 s (UniAD: the error at t), the convention of the paper's nuScenes table
  goal: minimize
parameters:
  config:
    values:
      - configs/ablations/video_mode_frozen.yaml
      - configs/ablations/video_mode_isolated.yaml
      - configs/ablations/video_mode_joint.yaml
      - configs/ablations/video_mode_official.yaml
command:
  - ${env}
  - drivelaw
  - fit
  - --config
  - configs/stage3.yaml
  - --test_after_fit=true
  - ${args}
