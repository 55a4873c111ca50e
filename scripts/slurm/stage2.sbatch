#!/bin/bash
# Stage 2 (the 2B Video DiT at 1280x704x25) with FSDP2 on 2 nodes x 8 GPUs.
#   sbatch scripts/slurm/stage2.sbatch
# SLURM starts one task per GPU; Lightning's SLURMEnvironment reads the ranks and the master
# address from SLURM's variables, so nothing here launches processes or sets up communication.
# trainer.devices and trainer.num_nodes must match --ntasks-per-node and --nodes.
#SBATCH --job-name=drivelaw-stage2
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=8
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=12
#SBATCH --time=72:00:00
#SBATCH --signal=SIGUSR1@120
#SBATCH --output=logs/%x-%j.out

set -euo pipefail
export OMP_NUM_THREADS=8

srun drivelaw fit \
  --config configs/stage2.yaml \
  --config configs/trainer/fsdp.yaml \
  --trainer.devices=8 \
  --trainer.num_nodes=2 \
  --model.init_args.pretrained="${LTX_VIDEO_DIR:?set LTX_VIDEO_DIR to your local LTX-Video folder}"
# Shards: configs/stage2.yaml's data/shards/{train,val}-*.tar, relative to the submit folder
# (override with --data.init_args.train_shards=...). SIGUSR1 two minutes before the time limit
# makes Lightning save a checkpoint and requeue the job, which then resumes from it.
