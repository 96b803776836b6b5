# The play table with all 34 CALVIN tasks, in the paper-like protocol (CALVIN's official
# sequences, 360 steps per instruction, language held out), at smoke model scale. Blocks sit on
# CALVIN-style spots (table, both sides of the cabinet; the cabinet has no roof so a top-down
# grasp fits). The scripted expert solves every task >= 80% of the time
# (python -m benchmarks.expert_success). Everything not listed comes from the dataclass defaults
# and the `smoke` preset of the policy.
name: playtable_full
seed: 0
policy: mdt
model_preset: smoke
env:
  task_set: all            # CALVIN's 34 tasks (default: the 8 articulated ones)
  image_size_static: 96
  image_size_gripper: 64
data:
  benchmark: playtable
  collect:
    frames_train: 40000    # ~7x the smoke data: 34 tasks instead of 8
    frames_val: 2000
    parts: 2
    lang_fraction: 0.01    # CALVIN's label density: about 1 labelled window per 100 frames
    tasks_per_episode: 8
    home_prob: 0.5         # half the tasks start near the reset pose, where eval chains start
    action_noise: 0.3      # DART: noisy execution, clean labels
train:
  max_steps: 3000
  batch_vis: 32
  batch_lang: 32
  lr: 3.0e-4
  warmup_steps: 100
  checkpoint_every: 500
  log_every: 50
eval:
  sequences: official      # CALVIN's get_sequences (docs/calvin.md, "Evaluation-sequence generator")
  num_chains: 100          # CALVIN uses 1000; 100 keeps a CPU evaluation under an hour
  chain_length: 5
  max_steps_per_task: 360  # CALVIN's EP_LEN
  num_workers: 2
