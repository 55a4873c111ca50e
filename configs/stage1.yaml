# DriveLaW stage 1: Video DiT on long, low-resolution clips (paper sec. 3.5 / 4.1).
# The paper's 740x352x121 becomes 736x352x121: the VAE compresses 32x in space, so both sizes
# must be multiples of 32 (clips are scaled to cover 736x352 and center-cropped).
# 30k iterations, batch 4, AdamW lr 1e-5 decaying linearly to 1e-6 (the released code's), weight
# decay 5e-2, bf16. Stage 2 starts from this run's checkpoint (its model.init_args.init_checkpoint:
# auto). Outputs: <default_root_dir>/stage1.
# Val/test/predict decode hybridly as the paper writes it (t1 0.05, noise scale t1).
# CPU try-out: add --config configs/tiny.yaml.
seed_everything: 0
stage: stage1
trainer:
  max_steps: 30000
  precision: bf16-mixed
  gradient_clip_val: 1.0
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
      name: stage1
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
    - class_path: drivelaw.callbacks.VideoPredictionWriter
    - class_path: drivelaw.callbacks.VideoMetricsReport  # drivelaw test: FID / FVD table + test_metrics.json
      init_args:
        i3d_weights: null         # local i3d_pretrained_400.pt (null: FVD skipped, said so)
        inception_weights: null   # local pt_inception-2015-12-05-6726825d.pth (null: FID skipped)
        # FVD needs > 400 clips (I3D's 400 features) and nuScenes val has 150 scenes of ~20 s: vista's
        # one window per scene gives 150 (FVD n/a). spread: per_scene windows per scene, non-overlapping
        # where they fit, else spread evenly: 150 x 3 = 450 clips (here 15 s windows, 2.25 s apart).
        # epona: non-overlapping windows only, per_scene at most (one 15 s window fits a scene).
        sampler: spread
        per_scene: 3
        fvd_frames: null          # I3D sees all 112 predicted frames (FVD-112); 16: FVD-16 on the first 16
    - class_path: drivelaw.callbacks.FVDLogger  # generated val clips to W&B every 2000 steps
      init_args:
        every_n_steps: 2000
        num_clips: 8
        i3d_weights: null
        inception_weights: null
    - class_path: drivelaw.callbacks.NoiseReinjection  # paper sec. 3.3; inference only
      init_args:
        beta: 1.0
        strength: 0.3
        steps: 3
        recipe: paper  # the paper's eq. 6-8 (x0 = x_s - s v); official: the released inference's step (README "Official weights")
model:
  class_path: drivelaw.lit.video.VideoWorldModel
  init_args:
    preset: paper
    pretrained: checkpoints/LTX-Video-0.9.1
    history_frames: 9
    optimizer:
      class_path: torch.optim.AdamW
      init_args:
        lr: 1.0e-05
        weight_decay: 0.05
    # The paper gives lr 1e-5 and calls only stage 3's rate fixed; the released trainer decays it
    # linearly to a tenth over the run (DriveLaW-Video/Train/configs/drivelaw_video.yaml
    # scheduler_type: linear, steps: 30000; ltxv_trainer/trainer.py _create_scheduler: LinearLR,
    # end_factor 0.1, total_iters = steps). There accelerate steps it once per process per
    # optimizer step, so on N GPUs it reaches 0.1 after 30000 / N steps; this decays over the
    # 30k steps its config names. Past total_iters LinearLR holds 0.1 x lr.
    lr_scheduler:
      class_path: torch.optim.lr_scheduler.LinearLR
      init_args:
        start_factor: 1.0
        end_factor: 0.1
        total_iters: 30000
    gradient_checkpointing: true
    sampling_steps: 30
    # Guidance, conditioning noise, the anchor frame, the prompt length: the paper gives none of them,
    # and these stay at drivelaw's defaults (no guidance, clean conditioning, no anchor, the preset's
    # 128 tokens) rather than the release's (guidance 3 against a negative prompt, noise 0.15, the
    # anchor, 256 tokens, RoPE at 25 fps: configs/official/video_predict.yaml; README, "Official
    # weights"), because configs/tiny.yaml, which overlays every stage with shared fields only, could
    # not switch them off for the README main job, whose tiny DiT never learned an unconditional
    # branch (prompt_dropout 0; the release leans on LTX-Video's pretraining for it). Turn them on
    # per run: --model.init_args.guidance_scale 3 --model.init_args.negative_prompt "...", etc.
    # Hybrid decoding as the paper writes it (sec. 3.2): z_t1 = (1 - t1) z0 + t1 eps, decoded at
    # D(z_t1, t1); hybrid_noise_scale stays null (= t1). t1 0.05 is LTX-Video 0.9.1's decode_timestep.
    # Not LTX's decode_noise_scale 0.025: the released code does not use it for this. Its video
    # inference (DriveLaW-Video/Infer/infer.py) calls LTXConditionPipeline without decode
    # arguments, so decode_timestep 0.0 and noise = timestep = 0; only DriveLaW-Act's video
    # previews (runner/ge_inferencer.py, ge_trainer.py) pass decode_timestep 0.03 with noise 0.025.
    hybrid_t1: 0.05
    # Generation (predict, test metrics, FVDLogger, reinjection's decodes) encodes and decodes with
    # diffusers' VAE tiling, as the released video inference (DriveLaW-Video/Infer/infer.py:
    # pipe.vae.enable_tiling()); 736x352: two 512-pixel tiles across, one down. Training losses encode untiled (as preprocess).
    vae_tiling: true
data:
  class_path: drivelaw.data.VideoClipDataModule
  init_args:
    num_frames: 121
    width: 736
    height: 352
    fps: 8.0
    history_frames: 9
    train_shards:
      - data/shards/train-nuscenes-*.tar
      - data/shards/train-nuplan-*.tar
    val_shards:
      - data/shards/val-nuscenes-*.tar
    batch_size: 4
    num_workers: 8
    uint8_frames: true  # frames cross to the training process as uint8, decoded into reused buffers; floats on the GPU
