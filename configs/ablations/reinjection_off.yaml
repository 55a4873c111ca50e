# overlays: stage1 stage2
# Noise reinjection off (paper Table 9): video generation without noise reinjection. Appends a
# NoiseReinjection that reinjects before no step; it replaces the stage's (one reinjection per model),
# and the stage's other callbacks stay as they are, FID / FVD weights included.
trainer:
  callbacks+:
    - class_path: drivelaw.callbacks.NoiseReinjection
      init_args: {steps: 0}
