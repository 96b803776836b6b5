# Paper appendix, Tab. "prediction horizon MGF": foresight distance v in {1, 3, 9} frames.
name: mgf_foresight
description: MGF foresight distance ablation (paper Tab. prediction horizon)
base: configs/playtable_smoke.yaml
metric: {name: eval/avg_len, mode: max}
cpu_per_trial: 0.66   # three one-thread smoke trials share a 2-core laptop; --cpu-per-trial changes it
search: {algorithm: grid, seeds: [0]}
params:
  model.mgf.foresight: {grid: [1, 3, 9]}
