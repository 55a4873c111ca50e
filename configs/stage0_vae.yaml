# DriveLaW stage 0 (optional): fine-tune the LTX-Video VAE on driving clips (drivelaw.lit.vae).
# The paper keeps LTX-Video 0.9.1's VAE frozen in stages 1-3; this stage adapts it to a new
# domain or trains one from scratch (pretrained: null). Losses as LTX-Video's VAE training:
# pixel L1, KL, video-DWT over eight 3D Haar sub-bands and a paired reconstruction GAN (from step
# 5000), with the timestep-conditioned decoder trained on latents noised up to t = 0.2. The
# values below are drivelaw's choice (the paper gives none for this stage).
# Use the result in any stage: drivelaw export --ckpt CKPT --out DIR, then model.init_args.vae=DIR/vae.
# Outputs go to <default_root_dir>/stage0. CPU try-out: add --config configs/tiny.yaml.
# Several GPUs: configs/trainer/fsdp.yaml, or configs/trainer/ddp.yaml with
# --trainer.strategy.init_args.find_unused_parameters=true (the GAN's second backward pass).
seed_everything: 0
stage: stage0
trainer:
  max_steps: 20000
  precision: bf16-mixed
  log_every_n_steps: 50
  val_check_interval: 2000
  check_val_every_n_epoch: null
  limit_val_batches: 8
  default_root_dir: outputs
  plugins:
    - class_path: drivelaw.lit.checkpoint_io.AtomicCheckpointIO  # a kill while saving never leaves half a last.ckpt
  logger:
    class_path: lightning.pytorch.loggers.WandbLogger
    init_args:
      project: drivelaw
      name: stage0
  callbacks:
    - class_path: drivelaw.callbacks.SkipReport  # data/skipped/* per epoch, summed over ranks; <log dir>/skipped.json
    - class_path: drivelaw.callbacks.OOMReport  # an out-of-memory error names the batch's keys and shapes, and the knobs
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        every_n_train_steps: 2000
        save_last: true
        save_top_k: -1
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args:
        logging_interval: step
    - class_path: drivelaw.callbacks.VideoPredictionWriter  # drivelaw predict: input | reconstruction mp4s
model:
  class_path: drivelaw.lit.vae.VideoAutoencoder
  init_args:
    preset: paper
    pretrained: checkpoints/LTX-Video-0.9.1
    optimizer:
      class_path: torch.optim.AdamW
      init_args:
        lr: 1.0e-05
        weight_decay: 0.0
    l1_weight: 1.0
    detail_weight: 0.0  # LTX's plain L1; > 0 weights high-contrast pixels up (vae: synthetic uses 4)
    kl_weight: 1.0e-06
    dwt_weight: 0.1
    gan_weight: 0.1
    gan_start_step: 5000
    max_decode_timestep: 0.2
    gradient_clip: 1.0  # manual optimization (VAE + discriminator): clipping is the module's, not the trainer's
data:
  class_path: drivelaw.data.VideoClipDataModule
  init_args:
    num_frames: 17
    width: 768
    height: 512
    fps: 8.0
    history_frames: 1
    train_shards:
      - data/shards/train-nuscenes-*.tar
      - data/shards/train-nuplan-*.tar
    val_shards:
      - data/shards/val-nuscenes-*.tar
    batch_size: 2
    num_workers: 8
    uint8_frames: true
