# overlays: stage1 stage2
# Noise reinjection as the released video inference runs it (recipe: official; README, "Official
# weights"): its x0 pass runs without the anchor with the history tokens at the step's level,
# x0 = x_s + s v, the mask zero-pads the Laplacian and thresholds at torch.std, and its noise lands
# on the history tokens too. The stage's beta / strength / steps; configs/official/video_predict.yaml
# holds the release's whole inference. Appends a NoiseReinjection that replaces the stage's (one
# reinjection per model); the stage's other callbacks stay as they are, FID / FVD weights included.
trainer:
  callbacks+:
    - class_path: drivelaw.callbacks.NoiseReinjection
      init_args: {beta: 1.0, strength: 0.3, steps: 3, x0_from: extra_pass, recipe: official}
