# overlays: stage3
# Ego prior + flow residual (not in the paper): an Ego Status MLP on standardized ego status,
# correcting a kinematic plan, plans from ego status with its own L1 loss, and the Action DiT's
# flow learns only the trajectory minus that plan, so what it adds is what the features show.
# Compare it with configs/ablations/baseline_ego_prior.yaml (the same prior alone) and read the
# derangement penalty: on the tiny chain it plans 1.24 m at 3 s against the NAVSIM MLP's 1.38 m
# and the prior alone's 1.20 m, with no penalty (README, "Where the tiny chain stands").
model:
  init_args:
    ego_prior: true
    kinematic_residual: false  # the ego prior's own kinematic plan replaces tiny_planner.yaml's
