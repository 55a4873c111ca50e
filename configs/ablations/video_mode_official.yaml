# overlays: stage3
# The released code's stage 3 (its run_training_videodrive.py, train_mode action_full; ge_trainer
# alike): every Video DiT weight trains, on the action loss alone (it computes no video loss in that
# mode and nothing is detached). At denoise step 1 that loss reaches no weight after the last block
# read (the output head): drivelaw freezes those, so DDP runs it too. stage3.yaml already holds the
# rest of its recipe (warm-up, EMA, prompt dropout, logit-normal action times).
# The paper describes gradient isolation instead (the stage-3 default, video_mode: isolated).
# With no video loss the planner runs no video-loss pass, so the future frames are not decoded.
model:
  init_args:
    video_mode: joint
    video_loss_weight: 0.0
data:
  init_args:
    with_future_frames: false
