# Noise-reinjection ablation (paper Table 9): stage 2 with and without the NoiseReinjection
# callback, ranked on the FVD of `drivelaw test` (set the callbacks' i3d_weights / inception_weights
# to local files, in the stage config or an --extra-config overlay of its callback list, or FID and
# FVD are skipped and said so; the rows' overlays only append a NoiseReinjection and keep them).
# Reinjection acts at inference only, so the runs train the same model; the rows differ in how the
# test clips are generated.
name: noise_reinjection
project: drivelaw  # the stage configs' WandbLogger project: `wandb sweep` creates the sweep where its runs log
method: grid
metric:
  name: test/fvd
  goal: minimize
parameters:
  config:
    values:
      - configs/ablations/reinjection_on.yaml
      - configs/ablations/reinjection_off.yaml
      - configs/ablations/reinjection_official_x0.yaml  # the released code's x0 sign alone (README, "Official weights")
      - configs/ablations/reinjection_official.yaml  # the released inference's whole reinjection step
command:
  - ${env}
  - drivelaw
  - fit
  - --config
  - configs/stage2.yaml
  - --test_after_fit=true
  - ${args}
