# overlays: stage3
# Denoise-step ablation (paper Table 6): Video DiT features at denoise step t=5, on the schedule the
# official code reads its planner's features from (its pipeline_ltx_condition_infer: a 10-step
# linear-quadratic loop, unshifted). The three rows sit at sigma 1.0 / 0.98 / 0.347 (t=1/5/10); on
# stage 3's default 30-step shifted schedule they would sit at about 1.0 / 0.987 / 0.964 at its
# token count, nearly one noise level. The test report prints the sigma (test/feature_sigma).
model:
  init_args:
    denoise_step: 5
    sampling_steps: 10
    sampling_schedule: linear_quadratic
