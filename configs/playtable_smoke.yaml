# The built-in default: the play table at smoke scale, small enough for 2 CPU cores in minutes.
# Everything not listed here comes from the dataclass defaults (platform/config/schema.py) and the
# `smoke` preset of the policy (models/mdt/config.py).
name: playtable_smoke
seed: 0
policy: mdt
model_preset: smoke
env:
  image_size_static: 96
  image_size_gripper: 64
data:
  benchmark: playtable
  collect:
    frames_train: 24000   # 6000 gave 0.24 first-instruction success; 24000 0.38 (README, smoke)
    parts: 2
    lang_fraction: 0.01   # CALVIN's label density: about 1 labelled window per 100 frames
    home_prob: 0.5        # half the tasks start near the reset pose, where eval chains start
    action_noise: 0.3     # DART: noisy execution, clean labels, so the policy learns recovery
train:
  max_steps: 900          # 1200 fit no 20-min sweep; 800 -> 900 steps (README, smoke; results/smoke_tuning.md)
  batch_vis: 32
  batch_lang: 32
  lr: 2.0e-3              # paper 1e-4 at batch 512; this tiny model learns fastest at 2e-3 (README)
  warmup_steps: 50
  checkpoint_every: 300
  log_every: 50
eval:
  num_chains: 50          # 20 chains could not tell 0.25 from 0.60 first-instruction success
  chain_length: 5
  max_steps_per_task: 360 # CALVIN's EP_LEN
  num_workers: 2
