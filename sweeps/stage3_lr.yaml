# Learning-rate search for stage 3 (the paper trains at a fixed 3e-5): 8 draws, log-uniform
# between 1e-5 and 1e-3. Offline, `drivelaw sweep` draws them from a seeded generator (--seed).
name: stage3_lr
project: drivelaw  # the stage configs' WandbLogger project: `wandb sweep` creates the sweep where its runs log
method: random
run_cap: 8
metric:
  name: test/l2_uniad_3s  # L2 at 3 s (UniAD: the error at t), the convention of the paper's nuScenes table
  goal: minimize
parameters:
  model.init_args.optimizer.init_args.lr:
    distribution: log_uniform_values
    min: 1.0e-05
    max: 1.0e-03
command:
  - ${env}
  - drivelaw
  - fit
  - --config
  - configs/stage3.yaml
  - --test_after_fit=true
  - ${args}
