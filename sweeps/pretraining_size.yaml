# Video pretraining size ablation (paper Table 4): the planner on a Video DiT with no driving
# pretraining (the LTX-Video weights as they are) and on the full stage 2. For the paper's
# intermediate rows, train stage 2 on a subset under a stage name of its own, e.g.
#   drivelaw fit --config configs/stage2.yaml --stage stage2_76k --data.init_args.train_shards='[...]'
# and add "auto:stage2_76k" to the values.
name: pretraining_size
project: drivelaw  # the stage configs' WandbLogger project: `wandb sweep` creates the sweep where its runs log
method: grid
metric:
  name: test/l2_uniad_3s  # L2 at 3 s (UniAD: the error at t), the convention of the paper's nuScenes table
  goal: minimize
parameters:
  model.init_args.video_checkpoint:
    values: [none, auto]
command:
  - ${env}
  - drivelaw
  - fit
  - --config
  - configs/stage3.yaml
  - --test_after_fit=true
  - ${args}
