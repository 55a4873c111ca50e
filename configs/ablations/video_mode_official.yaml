# overlays: stage3
# The released code's stage 3 (its ge_trainer, train_mode action_full): every Video DiT weight
# trains, on the action loss alone (its video loss is 0 in that mode and nothing is detached).
# The paper describes gradient isolation instead (the stage-3 default, video_mode: isolated).
# With no video loss the planner runs no video-loss pass, so the future frames are not decoded.
model:
  init_args:
    video_mode: joint
    video_loss_weight: 0.0
data:
  init_args:
    with_future_frames: false
