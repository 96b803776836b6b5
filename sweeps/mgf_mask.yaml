# Paper appendix, Tab. "masking rate MGF": MGF masking ratio in {0.5, 0.75, 1.0}.
name: mgf_mask
description: MGF masking ratio ablation (paper Tab. masking rate)
base: configs/playtable_smoke.yaml
metric: {name: eval/avg_len, mode: max}
cpu_per_trial: 2   # smoke trials use both cores of a laptop; --cpu-per-trial changes it
search: {algorithm: grid, seeds: [0]}
params:
  model.mgf.mask_ratio: {grid: [0.5, 0.75, 1.0]}
