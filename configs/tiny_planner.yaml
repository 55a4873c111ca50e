# overlays: stage3
# Stack after configs/tiny.yaml.
# The tiny chain's planner recipe: what makes the tiny Action DiT use the tiny stage-2 Video DiT's
# features on the synthetic world (README, "Where the tiny chain stands": measured training on
# world seed 101 and scoring on seed 202). Features are cached once, then the planner trains
# from the feature shards (cached as float32: the measured figures) in 2 to 3 minutes; the
# README's "Then plan on that world model" gives the commands.
trainer:
  max_steps: 2000  # L2 at 3 s 1.33 / 1.31 m, derangement penalties of 4.7 / 6.3 standard errors (README: seeds 202 / 303)
  val_check_interval: 500
model:
  init_args:
    # Frozen, not isolated: the features' statistics are fitted once at fit start, and an
    # isolated Video DiT at the tiny learning rate would move its features away from them.
    video_mode: frozen
    # Per-token, per-channel standardization: the tiny VAE's latents hold the scene as a small
    # variation on a per-position constant that the Action DiT's LayerNorm keeps (without it the
    # derangement penalty is -0.002 +- 0.007 m).
    feature_norm: true
    normalizer_batches: 64  # 2048 clips / 32: the whole train split fits the statistics
    # The history frames' tokens only: the tiny Video DiT's noised future tokens drown them.
    feature_tokens: history
    # The flow plans the trajectory minus the kinematic plan (present velocity, present braking kept
    # to standstill; nothing learned beside the flow): the near poses come out precise. Without it
    # the first pose's error breaks the comfort bound on some clips and the planner is only level
    # with the ego-status MLP (README, "Where the tiny chain stands"; not in the paper).
    kinematic_residual: true
    # Score the plan from the noise's mean (the measured figures); 1 samples as the paper does.
    action_noise_scale: 0.0
    # The recipe the figures were measured with, where stage3.yaml now takes the released trainer's
    # (its logit-normal flow times, prompt dropout and EMA): uniform times, no dropout (the cached
    # features carry their prompts), no EMA (its 3000 plain-copy steps outlast this run).
    action_time_sampling: uniform
    prompt_dropout: 0.0
    ema: null
    # tiny.yaml's lr of 1e-3 decays to 1e-5 over the run; T_max below trainer.max_steps is refused.
    # The ego-status MLP stacked after this file trains on the same schedule (at a constant 1e-3
    # its 3 s L2 swings to 1.83 m; the planner's does not move).
    lr_scheduler:
      class_path: torch.optim.lr_scheduler.CosineAnnealingLR
      init_args:
        T_max: 2000
        eta_min: 1.0e-05
data:
  init_args:
    batch_size: 32
    with_future_frames: false  # a frozen Video DiT has no video loss
    synthetic:
      # The number of distinct scenes is what the planner learns the scene from (in the reliance
      # script's loop, 1024 clips planned 1.49 m against the ego MLP's 1.46 m; 2048: 1.38 / 1.42).
      train_scenes: 2048
      val_scenes: 64
      test_scenes: 512
      frames: 12  # 1.5 s of history + 4 s of future at the planning view's 2 Hz
      fps: 2.0
      seed: 101
      scenes_per_shard: 64
      workers: 2
      # Only the history frames are drawn (the future ones stay black): 31 ms a clip instead of 50,
      # the same pixels, poses and features. A video loss (with_future_frames: true) needs true.
      draw_future_frames: false
