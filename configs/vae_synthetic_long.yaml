# overlays: stage0_vae
# Stack after configs/tiny.yaml: `vae: synthetic`'s recipe (drivelaw.lit.vae_cache.SyntheticVAE)
# through the CLI, from scratch, on more scenes, at a lower rate and for as long as a GPU allows.
# The 400-step `vae: synthetic` keeps no more of the vehicles, signals and stop lines than one mean
# colour per latent cell (docs/tiny_chain.md, section 3); that is what this run is for:
#   drivelaw fit --config configs/stage0_vae.yaml --config configs/tiny.yaml --config configs/vae_synthetic_long.yaml \
#       --trainer.accelerator=gpu
#   drivelaw export --ckpt outputs/tiny/stage0/drivelaw/<run>/checkpoints/last.ckpt --out outputs/tiny/vae_long
#   python scripts/vae_objects.py --vae outputs/tiny/vae_long/vae      # PSNR on the object pixels
# then any tiny stage with --model.init_args.vae=outputs/tiny/vae_long/vae.
trainer:
  max_steps: 20000
  val_check_interval: 2000
  limit_val_batches: 2
model:
  init_args:
    vae: null  # from scratch (tiny.yaml's `synthetic` would fine-tune the cached 400-step VAE)
    detail_weight: 4.0
    gan_weight: 0.0
    sample_posterior: false
    decode_noise_start_step: 18000  # noised decoding in the last steps only, as SyntheticVAE
    max_decode_timestep: 0.1
    optimizer:
      class_path: torch.optim.AdamW
      init_args:
        lr: 3.0e-04  # fitting 8 fixed frames' objects: error 0.09 after 300 steps at 3e-4, 0.22 at 1e-3
        weight_decay: 0.0
    lr_scheduler:  # a tenth for the last fifth
      class_path: torch.optim.lr_scheduler.MultiStepLR
      init_args:
        milestones: [16000]
        gamma: 0.1
data:
  init_args:
    num_frames: 9
    fps: 8.0
    batch_size: 4
    synthetic:  # SyntheticVAE's clips (their own world seed), 2048 scenes instead of 640
      train_scenes: 2048
      val_scenes: 8
      frames: 9
      fps: 8.0
      seed: 7
      scenes_per_shard: 16
      workers: 2
