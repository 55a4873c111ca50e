# Training-strategy ablation (paper Table 7, FID and FVD of the video model): the full chain's
# stage-2 Video DiT ("Ours"), the stage-1 one ("w/o Second Stage Training") and a stage 2 trained
# from the LTX-Video weights ("w/o First Stage Training"), each tested on stage 2's clips. Nothing
# trains: `drivelaw test` builds the stage-2 model with each row's Video DiT (init_checkpoint
# auto:<stage>: the newest checkpoint of that stage under the same output root). Train the parents
# first:
#   drivelaw fit --config configs/stage1.yaml
#   drivelaw fit --config configs/stage2.yaml
#   drivelaw fit --config configs/stage2.yaml --config configs/ablations/without_stage1.yaml
# Set the callbacks' i3d_weights / inception_weights to local files (see noise_reinjection.yaml),
# or FID and FVD are skipped and said so. The planner on these Video DiTs (not a paper table):
# sweeps/pretraining_size.yaml with "auto:stage1" / "auto:stage2_without_stage1" added to its values.
name: training_strategy
project: drivelaw  # the stage configs' WandbLogger project: `wandb sweep` creates the sweep where its runs log
method: grid
metric:
  name: test/fvd
  goal: minimize
parameters:
  model.init_args.init_checkpoint:
    values: ["auto:stage2", "auto:stage1", "auto:stage2_without_stage1"]
command:
  - ${env}
  - drivelaw
  - test
  - --config
  - configs/stage2.yaml
  - ${args}
