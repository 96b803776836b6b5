# The paper's MDT (Tab. hyperparameters) on the play table at CALVIN's image sizes. Needs a GPU
# to train in reasonable time; the schedule follows the authors' CALVIN D runs.
name: playtable_paper
seed: 0
policy: mdt
model_preset: paper
env:
  image_size_static: 200
  image_size_gripper: 84
data:
  benchmark: playtable
  collect:
    frames_train: 200000
    parts: 8
    lang_fraction: 0.01
train:
  max_steps: 20000
  batch_vis: 128
  batch_lang: 128
  lr: 1.0e-4
  warmup_steps: 1000
  checkpoint_every: 1000
  log_every: 100
  precision: 16-mixed
eval:
  num_chains: 1000
  chain_length: 5
  max_steps_per_task: 360
  num_workers: 8
