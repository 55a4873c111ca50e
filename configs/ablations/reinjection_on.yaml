# overlays: stage1 stage2
# Noise reinjection on (paper Table 9, "w/ Noise Reinjection"): the stage configs' default,
# written out so that sweeps/noise_reinjection.yaml can name both rows as overlays.
trainer: {}
