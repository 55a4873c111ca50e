# overlays: stage2
# The released DriveLaW-Video weights generating as the released inference does (README, "Official weights"):
#   drivelaw predict --config configs/stage2.yaml --config configs/official/video_predict.yaml \
#       --model.init_args.negative_prompt "<infer.py's --negative_prompt default, copied by you>"
# DriveLaW-Video/Infer/infer.sh runs infer.py: diffusers' LTXConditionPipeline (its copy adds noise
# reinjection), 1280 x 704, 33 frames of which 9 condition, 30 steps, reinjection beta 1 / 0.3 / first 3
# steps. Everything else is the pipeline's default, stated here. The weights folder is the pipeline
# folder itself: nothing to import, init_checkpoint none. Also works on a drivelaw stage-2 checkpoint
# (--ckpt_path; its saved settings win over this file's, so pass these as --model.init_args.* there).
# Not reproduced: the random draws themselves (one generator seeded 42 there), diffusers' VAE tiling
# (vae.enable_tiling(), on at this size), its resize (stretch, no crop; drivelaw covers and crops), and
# the mask in bfloat16 (drivelaw computes it in float32).
model:
  init_args:
    preset: paper-0.9.5           # DriveLaW-Video fine-tunes LTX-Video 0.9.5
    pretrained: checkpoints/DriveLaW-Video
    init_checkpoint: none
    history_frames: 9
    frozen_dtype: bfloat16        # the pipeline runs VAE and T5 in bf16 too (torch_dtype=torch.bfloat16)
    sampling_steps: 30
    sampling_schedule: linear_quadratic  # the pipeline's levels, on 0.9.5's unshifted scheduler
    sampling_shift: null
    guidance_scale: 3.0           # the pipeline's default; infer.py passes none
    negative_prompt: null         # set it to infer.py's --negative_prompt default (not copied here); null guides against ""
    conditioning_noise_scale: 0.15  # image_cond_noise_scale: history and anchor shown as clean + 0.15 s^2 eps
    anchor_frame: true            # infer.py's "transition anchor": the last history frame again, as an image at frame 9
    rope_frame_position: first    # the pipeline's video_coords: latent frame f at pixel frame max(0, 8f - 7)
    rope_fps: 25.0                # frame_rate's default: infer.py's --frame_rate 8 reaches only the mp4 writer
    prompt_tokens: 256            # max_sequence_length's default (the release's trainer encodes 256 too)
    prompt_mask_in_encoder: true  # its T5 runs with the padding mask (the trainer's does not)
    conditioning_latents: sample  # the VAE posterior sampled, as retrieve_latents(..., generator)
    hybrid_t1: null               # decode_timestep 0, noise scale 0: plain decoding (timestep 0)
data:
  init_args:
    num_frames: 33
    width: 1280
    height: 704
    fps: 8.0
    history_frames: 9
trainer:
  callbacks+:
    - class_path: drivelaw.callbacks.NoiseReinjection  # replaces the stage's: one reinjection per model
      # infer.sh's values, and the release's step (recipe: official, not the paper's eq. 6-8): its x0 pass runs
      # without the anchor with the history tokens at the step's level, x0 = x_s + s v; the mask zero-pads the
      # Laplacian, thresholds at torch.std and folds by F.interpolate; its noise lands on the history too.
      init_args: {beta: 1.0, strength: 0.3, steps: 3, x0_from: extra_pass, recipe: official}
