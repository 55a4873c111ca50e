# DriveLaW stage 3: DriveLaW-Act, a flow-matching Action DiT on the stage-2 Video DiT's features
# (paper sec. 3.4 / 4.1): 4 history frames at 2 Hz, 8 poses at 0.5 s over 4 s, batch 192,
# 44k steps, AdamW lr 3e-5 (fixed), weight decay 1e-5, 5 action steps, features of the first
# video denoise step, gradient isolation (the Video DiT keeps its own video loss).
# Where the paper is silent the values are the released DriveLaW-Act trainer's
# (DriveLaW-Act/navsim/agents/videodrive/run_training_videodrive.py, run by its
# scripts/training/run_videodrive_train.sh with configs/ltx_model/video_model_infer_navsim.yaml):
# AdamW betas (0.9, 0.95), a 1000-step warm-up to the fixed rate, gradient-norm clipping at 1.0,
# an EMA of the trained weights, 6% prompt dropout and logit-normal action flow times.
# Set model.init_args.pretrained (LTX-Video folder). video_checkpoint: auto takes the newest stage-2
# checkpoint under the same output root (<default_root_dir>/stage2) and stops if there is none;
# give a path instead, or none. Outputs go to <default_root_dir>/stage3.
# CPU try-out: add --config configs/tiny.yaml. Ablations: --config configs/ablations/<name>.yaml.
seed_everything: 0
stage: stage3
trainer:
  max_steps: 44000  # paper (the released trainer's config says 100k steps or 100 epochs, whichever first)
  precision: bf16-mixed
  gradient_clip_val: 1.0  # the paper is silent; the released trainer's max_grad_norm (by norm, Lightning's default)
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
    action_steps: 5  # paper ("5 steps for trajectory planning"; the released agent samples 10)
    # Flow times of the action loss: the paper is silent; the released trainer draws them from its
    # shifted logit-normal sampler, whose shift for the 8 poses is 0.586 (std 1): t = sigmoid(0.586 + n).
    action_time_sampling: logit_normal
    action_time_logit_mean: 0.586
    action_time_logit_std: 1.0
    # The paper is silent; the released trainer's caption_dropout_p. It drops to a fixed negative
    # prompt written in its trainer (not copied here): set dropout_prompt to that text to match it.
    prompt_dropout: 0.06
    # The paper is silent; the released trainer keeps diffusers' EMAModel of every trained weight with
    # these settings and validates with it: a plain copy up to step 3000, then a decay rising
    # to 0.999 (about step 8000). Evaluation, test and predict plan with the average.
    ema:
      decay: 0.999
      min_decay: 0.0
      update_after_step: 3000
      use_ema_warmup: true
      inv_gamma: 0.5
      power: 0.75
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
        lr: 3.0e-05  # paper
        weight_decay: 1.0e-05  # paper
        betas: [0.9, 0.95]  # the paper is silent; the released code's (its stage-3 yaml: beta1 0.9, beta2 0.95)
    # "A fixed learning rate" (paper) after the released trainer's warm-up (constant_with_warmup,
    # lr_warmup_steps 1000: from 0; LinearLR cannot start at 0, so from a thousandth).
    lr_scheduler:
      class_path: torch.optim.lr_scheduler.LinearLR
      init_args:
        start_factor: 1.0e-03
        end_factor: 1.0
        total_iters: 1000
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
