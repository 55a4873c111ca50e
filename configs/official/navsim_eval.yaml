# overlays: stage3
# The released DriveLaW weights on navtest with the official inference recipe (README, "Official weights"):
#   drivelaw import-official --video checkpoints/DriveLaW-Video --act checkpoints/DriveLaW-Act --out official.ckpt
#   drivelaw test --config configs/stage3.yaml --config configs/official/navsim_eval.yaml --ckpt_path official.ckpt
# import-official writes the same model settings into the checkpoint, and a checkpoint's saved
# settings win over a config file's; this file states them and sets the data side: 4 front-camera
# frames at 2 Hz, 1344 x 768, 8 poses at 0.5 s. Set model.init_args.constant_prompt to the official
# agent's prompt (not copied here). Not yet official: posterior sampling and the per-frame tiled VAE
# encoding (drivelaw encodes the posterior mean), so these plans are not the official plans yet.
model:
  class_path: drivelaw.lit.planner.ChainedPlanner
  init_args:
    preset: paper-0.9.5
    pretrained: checkpoints/DriveLaW-Video
    video_checkpoint: none
    video_mode: frozen          # the official stage 3 has no gradient isolation; at test time nothing trains
    action_arch: official       # the released action expert, its trajectory range and 10-step schedule
    action_steps: 10
    action_noise_scale: 1.0
    feature_blocks: null        # every Video DiT block: action block j reads video block j
    feature_tokens: all         # history and future tokens
    feature_norm: false
    future_latent_frames: 2     # 4 history + 2 pure-noise latent frames, one Video DiT pass
    history_rate_hz: 1.0        # RoPE: latent frame f at f / 20, as the official video_coords (tested)
    denoise_step: 1
    sampling_schedule: linear_quadratic  # the official pipeline's levels: 10 steps on 0.9.5's unshifted scheduler
    sampling_steps: 10
data:
  init_args:
    width: 1344
    height: 768
    with_future_frames: false
