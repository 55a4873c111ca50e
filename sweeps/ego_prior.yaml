# Ego-pathway ablation (not in the paper): the planner as the paper builds it, the planner refining
# an ego prior (model.init_args.ego_prior), that prior alone (the baseline a planner with an ego
# prior has to beat for its features to count), and the paper's two baselines (ego-status MLP,
# constant velocity). Read each planner run's derangement penalty in test_metrics.json beside its
# L2. scripts/gpu_chain_check.sh runs it on cached features.
name: ego_prior
project: drivelaw  # the stage configs' WandbLogger project: `wandb sweep` creates the sweep where its runs log
method: grid
metric:
  name: test/l2_uniad_3s  # L2 at 3 s (UniAD: the error at t), the convention of the paper's nuScenes table
  goal: minimize
parameters:
  config:
    values:
      - configs/ablations/representation_video.yaml
      - configs/ablations/ego_prior.yaml
      - configs/ablations/baseline_ego_prior.yaml
      - configs/ablations/baseline_ego_status_mlp.yaml
      - configs/ablations/baseline_constant_velocity.yaml
command:
  - ${env}
  - drivelaw
  - fit
  - --config
  - configs/stage3.yaml
  - --test_after_fit=true
  - ${args}
