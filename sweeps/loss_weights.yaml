# Loss weights of L_MDT = L_SM + alpha L_MGF + beta L_CLA (paper Eq. total loss; the paper
# uses alpha = beta = 0.1), searched with Optuna's TPE sampler.
name: loss_weights
description: Optuna search over the MGF (alpha) and CLA (beta) loss weights
base: configs/playtable_smoke.yaml
metric: {name: eval/avg_len, mode: max}
cpu_per_trial: 0.66   # three one-thread smoke trials share a 2-core laptop; --cpu-per-trial changes it
search: {algorithm: optuna, num_samples: 6, seeds: [0], sampler_seed: 0}
params:
  model.mgf.weight: {loguniform: [0.01, 1.0]}
  model.cla.weight: {loguniform: [0.01, 1.0]}
