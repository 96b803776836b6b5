# Paper appendix, Tab. "masking rate MGF": MGF masking ratio in {0.5, 0.75, 1.0}.
name: mgf_mask
description: MGF masking ratio ablation (paper Tab. masking rate)
base: configs/playtable_smoke.yaml
metric: {name: eval/avg_len, mode: max}
cpu_per_trial: 0.66   # three one-thread smoke trials share a 2-core laptop; --cpu-per-trial changes it
search: {algorithm: grid, seeds: [0]}   # one seed: 18 min on 2 quiet cores (results/default_sweep.md); --seeds 0,1,2 for intervals over seeds too
# chains in rounds of 10 per seed up to 50 (platform/eval/sequential.py): a setting stops once its
# comparison is decided; with one seed every row runs to the cap, the 50 chains of a fixed design
sequential: {round_chains: 10, max_chains: 50}
params:
  model.mgf.mask_ratio: {grid: [0.5, 0.75, 1.0]}
