# overlays: stage3
# Baseline (paper Table 2, "Ego Status MLP"): replaces the planner. Stack it last (after
# configs/tiny.yaml too): a new class_path keeps only the options that class has.
model:
  class_path: drivelaw.lit.baselines.BaselinePlanner
  init_args:
    kind: ego_status_mlp
    optimizer:
      class_path: torch.optim.AdamW
      init_args:
        lr: 1.0e-03
        weight_decay: 1.0e-05
