# overlays: stage3
# Baseline: the planner's own ego pathway alone (model.init_args.ego_prior of ChainedPlanner): the
# Ego Status MLP on standardized velocity and acceleration, correcting a kinematic plan. A planner
# with ego_prior: true shows that its features add something only by beating this. Stack it last
# (after configs/tiny.yaml too): a new class_path keeps only the options that class has.
model:
  class_path: drivelaw.lit.baselines.BaselinePlanner
  init_args:
    kind: ego_prior
    optimizer:
      class_path: torch.optim.AdamW
      init_args:
        lr: 1.0e-03
        weight_decay: 1.0e-05
