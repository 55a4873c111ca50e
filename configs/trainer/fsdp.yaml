# FSDP2 over every GPU of every node: stack on any stage config (after it, before configs/tiny.yaml
# if you use that), e.g.
#   drivelaw fit --config configs/stage2.yaml --config configs/trainer/fsdp.yaml
# Each Video DiT / Action DiT block is one FSDP unit (drivelaw.distributed.parallelize), gathered in
# bf16 with gradients reduced in float32. Only rank 0 builds the Video DiT's weights; the other ranks
# build it on the meta device and receive their shards from rank 0. Checkpoints are folders with one shard per rank
# (torch.distributed.checkpoint); `drivelaw predict` / `drivelaw export` on one device read them.
# Several nodes: launch one process per GPU with SLURM (scripts/slurm/stage2.sbatch) or torchrun and
# set trainer.num_nodes; Lightning reads the ranks from the environment.
# One machine without GPUs (gloo): add --trainer.accelerator cpu --trainer.devices 2.
# Half the memory of the frozen VAE and T5 (stages 1-3): --model.init_args.frozen_dtype=bfloat16.
# Exactly one process's training on N ranks (for checks): --data.init_args.rank_split=batch
# --model.init_args.training_noise=keyed, at data.init_args.batch_size / N per rank.
trainer:
  num_nodes: 1
  strategy:
    class_path: drivelaw.distributed.FSDP2Strategy
    init_args:
      param_dtype: bfloat16         # float32 on CPU (gloo) or for exact comparisons
      reduce_dtype: float32
      activation_checkpointing: true
      compile: false                # torch.compile each block before sharding it
      reshard_after_forward: true
      save_distributed_checkpoint: true
