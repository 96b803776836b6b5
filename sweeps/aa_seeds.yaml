# Several seeds of one setting of the default sweep: the play table's between-seed and chain-level spreads
name: aa_seeds
description: one setting (MGF mask 0.75), seeds 0-3, for the spreads platform/stats.py uses
base: configs/playtable_smoke.yaml
metric: {name: eval/avg_len, mode: max}
cpu_per_trial: 0.66
search: {algorithm: grid, seeds: [0, 1, 2, 3]}
params:
  model.mgf.mask_ratio: {grid: [0.75]}
