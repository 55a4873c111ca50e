# CPU overlay for any stage: tiny models, synthetic shards generated on first use (cached under
# $DRIVELAW_CACHE or ~/.cache/drivelaw), a tiny VAE trained once on synthetic clips on first use
# (vae: synthetic; about 4.5 minutes on 2 cores, cached beside the shards), a few hundred steps, W&B offline.
#   drivelaw fit --config configs/stage2.yaml --config configs/tiny.yaml
# Outputs go to outputs/tiny/<stage>, so the stages of a tiny chain find each other's checkpoints.
# Only fields every stage shares are set here, so the same file overlays stages 0, 1, 2 and 3.
trainer:
  accelerator: cpu
  devices: 1
  precision: 32-true
  max_steps: 200
  log_every_n_steps: 10
  val_check_interval: 100
  limit_val_batches: 2
  num_sanity_val_steps: 0
  default_root_dir: outputs/tiny
  logger:
    class_path: lightning.pytorch.loggers.WandbLogger
    init_args:
      project: drivelaw
      name: tiny
      offline: true
model:
  init_args:
    preset: tiny
    pretrained: null
    vae: synthetic
    optimizer:  # tiny random models learn visibly in 200 steps at this rate (the stages' 1e-5 / 3e-5 suit pretrained ones)
      class_path: torch.optim.AdamW
      init_args:
        lr: 1.0e-03
        betas: [0.9, 0.999]  # torch's default, which docs/tiny_chain.md measured (stage 3 takes the released code's 0.95)
    lr_scheduler: null  # constant, as docs/tiny_chain.md measured (stages 1-2 decay over 30k steps)
data:
  init_args:
    source: synthetic
    train_shards: null  # the stage configs' real shard patterns: synthetic shards stand in for them
    val_shards: null
    width: 128
    height: 64
    batch_size: 2
    num_workers: 1
    synthetic:
      train_scenes: 16
      val_scenes: 4
      frames: 121
      width: 128
      height: 64
      scenes_per_shard: 4
