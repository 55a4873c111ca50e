# DriveLaW stage 3: DriveLaW-Act, a flow-matching Action DiT on the stage-2 Video DiT's features
# (paper sec. 3.4 / 4.1): 4 history frames at 2 Hz, 8 poses at 0.5 s over 4 s, batch 192,
# 44k steps, AdamW lr 3e-5 (fixed), weight decay 1e-5, 5 action steps, features of the first
# video denoise step, gradient isolation (the Video DiT keeps its own video loss).
# Set model.init_args.pretrained (LTX-Video folder). video_checkpoint: auto takes the newest stage-2
# checkpoint under the same output root (<default_root_dir>/stage2) and stops if there is none;
# give a path instead, or none. Outputs go to <default_root_dir>/stage3.
# CPU try-out: add --config configs/tiny.yaml. Ablations: --config configs/ablations/<name>.yaml.
seed_everything: 0
stage: stage3
trainer:
  max_steps: 44000
  precision: bf16-mixed
  gradient_clip_val: 1.0
  log_every_n_steps: 50
  val_check_interval: 2000
  check_val_every_n_epoch: null
  limit_val_batches: 32
  default_root_dir: outputs
  plugins:
    - class_path: drivelaw.lit.checkpoint_io.AtomicCheckpointIO  # a kill while saving never leaves half a last.ckpt
  logger:
    class_path: lightning.pytorch.loggers.WandbLogger
    init_args:
      project: drivelaw
      name: stage3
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
    - class_path: drivelaw.callbacks.PlanningPredictionWriter
    - class_path: drivelaw.callbacks.PlanningMetricsReport  # drivelaw test: L2 / collision / PDMS-style tables
    - class_path: drivelaw.callbacks.TrajectoryPlotLogger  # BEV plots of the first val samples to W&B
      init_args:
        every_n_validations: 1
        num_samples: 8
model:
  class_path: drivelaw.lit.planner.ChainedPlanner
  init_args:
    representation: video
    video_mode: isolated
    preset: paper
    pretrained: checkpoints/LTX-Video-0.9.1
    video_checkpoint: auto
    denoise_step: 1
    sampling_steps: 30
    action_steps: 5
    # The Video DiT's training pass (its video loss) holds 4 + 8 latent frames of 16 x 32 tokens = 6144
    # tokens per sample, 147k per rank at batch 24: recompute its block activations in the backward,
    # as the released stage 3 does (video_model_infer_navsim.yaml: gradient_checkpointing: True).
    # Even so one 80 GB GPU under DDP holds the DiT's fp32 weights, gradients and AdamW moments
    # (29 GiB) and the frozen VAE + T5 (21 GiB) besides ~16 GiB of saved block inputs: use
    # configs/trainer/fsdp.yaml at batch 24, or lower the batch and accumulate (README "What the paper's sizes need").
    gradient_checkpointing: true
    optimizer:
      class_path: torch.optim.AdamW
      init_args:
        lr: 3.0e-05
        weight_decay: 1.0e-05
        betas: [0.9, 0.95]  # the paper is silent; the released code's (its stage-3 yaml: beta1 0.9, beta2 0.95)
data:
  class_path: drivelaw.data.PlanningDataModule
  init_args:
    history_frames: 4
    history_rate_hz: 2.0
    future_poses: 8
    future_rate_hz: 2.0
    width: 1024  # the resolution of the paper's planning runtime (appendix, Table "Runtime performance on an NVIDIA H20 GPU");
    height: 512  # the released NAVSIM agent feeds 1344 x 768 (import-official sets that for its weights)
    with_future_frames: true
    train_shards:
      - data/shards/train-navsim-*.tar
    val_shards:
      - data/shards/test-navsim-*.tar
    batch_size: 24  # per rank: 24 on each of 8 GPUs is the paper's 192 in total (one GPU: raise it, or accumulate 8 batches)
    num_workers: 8
    uint8_frames: true  # frames cross to the training process as uint8, decoded into reused buffers; floats on the GPU
