# overlays: stage1 stage2
# Noise reinjection off (paper Table 9): video generation without the NoiseReinjection callback.
# Overlay on configs/stage1.yaml or stage2.yaml; the callback list is replaced by this one.
trainer:
  callbacks:
    - class_path: drivelaw.callbacks.SkipReport
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        every_n_train_steps: 2000
        save_last: true
        save_top_k: -1
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args:
        logging_interval: step
    - class_path: drivelaw.callbacks.VideoPredictionWriter
