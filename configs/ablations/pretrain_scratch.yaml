# overlays: stage3
# Video pretraining size ablation (paper Table 4, "0 (scratch)"): the planner on a Video DiT
# without driving-domain pretraining (the LTX-Video weights as they are). For the 76k / 3.8M
# rows, point video_checkpoint at stage-2 checkpoints trained on those subsets (limit the video
# run's data with its train_shards or trainer.max_steps).
model:
  init_args:
    video_checkpoint: none
