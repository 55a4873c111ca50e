# NAVSIM agent config (Hydra): drivelaw's planner inside NAVSIM's own scripts.
# Copy this file (scripts/navsim/drivelaw_agent.yaml) to $NAVSIM_DEVKIT_ROOT/navsim/planning/script/config/common/agent/drivelaw_agent.yaml,
# then, in NAVSIM's environment with drivelaw installed as the README's "NAVSIM" section says:
#   python $NAVSIM_DEVKIT_ROOT/navsim/planning/script/run_pdm_score.py agent=drivelaw_agent \
#     agent.checkpoint_path=/path/to/planner.ckpt experiment_name=drivelaw split=test scene_filter=navtest
# Every key below is an argument of drivelaw.integrations.navsim.DriveLawAgent (tests/test_navsim_adapter.py checks it).
_target_: drivelaw.integrations.navsim.DriveLawAgent
_convert_: 'all'

checkpoint_path: ???          # a drivelaw stage-3 planner checkpoint (.ckpt, or an FSDP2 checkpoint folder)
trajectory_sampling:          # NAVSIM v1.1's: 8 poses at 0.5 s
  _target_: nuplan.planning.simulation.trajectory.trajectory_sampling.TrajectorySampling
  _convert_: 'all'
  time_horizon: 4
  interval_length: 0.5
camera: cam_f0                # the camera the planner sees (the paper: front)
width: null                   # null: the frame size the planner was trained on (from the checkpoint)
height: null
history_frames: 4             # NAVSIM's num_history_frames
device: null                  # null: cuda when available
seed: 0                       # seed of the planner's initial noise (the same for every token)
vae: null                     # the training run's VAE folder, if the checkpoint's is not on this machine
pretrained: null              # the pretrained LTX-Video folder (DriveLaW-Video), if the checkpoint's is not on this machine
official_sampling: false      # true (with seed: 42) for imported official weights: the official code's draws
