# Data-parallel training (one full model per GPU), for models that fit one device (the planner,
# the tiny preset, the stage-0 VAE): stack on any stage config, e.g.
#   drivelaw fit --config configs/stage3.yaml --config configs/trainer/ddp.yaml
# Stage 0 with its GAN (gan_weight > 0) also takes --trainer.strategy.init_args.find_unused_parameters=true:
# the discriminator's backward pass reaches its own parameters only (refused without it).
# Several nodes: one process per GPU from SLURM or torchrun, and trainer.num_nodes.
# One machine without GPUs (gloo): add --trainer.accelerator cpu --trainer.devices 2.
trainer:
  num_nodes: 1
  strategy:
    class_path: lightning.pytorch.strategies.DDPStrategy
    init_args:
      find_unused_parameters: false
