# Paper Tab. "MDTV ssl ablations": CLA and MGF each on/off, four cells.
name: aux_losses
description: auxiliary losses on/off (paper Tab. SSL ablations)
base: configs/playtable_smoke.yaml
metric: {name: eval/avg_len, mode: max}
cpu_per_trial: 0.66   # three one-thread smoke trials share a 2-core laptop; --cpu-per-trial changes it
search: {algorithm: grid, seeds: [0]}
params:
  model.cla.enabled: {grid: [false, true]}
  model.mgf.enabled: {grid: [false, true]}
