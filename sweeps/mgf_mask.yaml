# Paper appendix, Tab. "masking rate MGF": MGF masking ratio in {0.5, 0.75, 1.0}.
name: mgf_mask
description: MGF masking ratio ablation (paper Tab. masking rate)
base: configs/playtable_smoke.yaml
metric: {name: eval/avg_len, mode: max}
search: {algorithm: grid, seeds: [0]}
params:
  model.mgf.mask_ratio: {grid: [0.5, 0.75, 1.0]}
