# overlays: stage1 stage2
# Noise reinjection with the released code's x0 estimate (README, "Official weights"): x_s + s v,
# i.e. (1 - 2s) x0 + 2s eps, where the paper's clean estimate is x_s - s v. The sign alone: the rest
# is drivelaw's paper-following step (recipe: paper); recipe: official is the release's whole step
# (configs/official/video_predict.yaml). Appends a NoiseReinjection with the stage's values and that
# estimate; it replaces the stage's (one reinjection per model), and the stage's other callbacks stay
# as they are, FID / FVD weights included.
trainer:
  callbacks+:
    - class_path: drivelaw.callbacks.NoiseReinjection
      init_args: {beta: 1.0, strength: 0.3, steps: 3, x0_estimate: official, recipe: paper}  # x_s + s v, as the released code
