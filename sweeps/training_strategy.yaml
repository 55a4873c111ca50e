# Training-strategy ablation (paper Table 7): the planner on the full chain's stage-2 Video DiT,
# on the stage-1 one ("w/o Second Stage Training"), and on a stage 2 trained from the LTX-Video
# weights ("w/o First Stage Training"). Train the parents first, under the same output root:
#   drivelaw fit --config configs/stage1.yaml
#   drivelaw fit --config configs/stage2.yaml
#   drivelaw fit --config configs/stage2.yaml --config configs/ablations/without_stage1.yaml
name: training_strategy
method: grid
metric:
  name: test/l2_uniad_3s  # L2 at 3 s (UniAD: the error at t), the convention of the paper's nuScenes table
  goal: minimize
parameters:
  model.init_args.video_checkpoint:
    values: [auto, "auto:stage1", "auto:stage2_without_stage1"]
command:
  - ${env}
  - drivelaw
  - fit
  - --config
  - configs/stage3.yaml
  - --test_after_fit=true
  - ${args}
