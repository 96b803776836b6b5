# MDT on a local LeRobot-format dataset (v3.0, or v2.1) at smoke scale, for 2 CPU cores: the
# smoke MDT, a few hundred steps, then the open-loop evaluation on held-out episodes (action
# error against the recorded chunks; there is no simulator). Format and mapping: docs/lerobot.md.
# The dataset's actions and state stay in their physical units (PushT pixels, joint angles,
# metres): the policy normalises them with statistics it keeps in its checkpoint and predicts
# in those units, so eval/action_mse and eval/action_mae are in the dataset's units too.
#
#   python -m platform.train configs/lerobot_example.yaml --set data.lerobot.path=DIR
#
# DIR holds meta/info.json. Set the keys below to the dataset's feature names (info.json's
# "features"); a key that is not there stops with the list of the features that would fit.
name: lerobot_example
seed: 0
policy: mdt
model_preset: smoke
model:
  image_size_static: 96   # frames are resized to these sizes once, into the cache
  image_size_gripper: 64
  mgf:
    image_size: 96
  # proprio_dim: 15       # robot_obs size (default 15); the state selection is zero-padded to it
  # action_dim: 7         # action size (default 7); e.g. 14 for a bimanual ALOHA dataset
data:
  benchmark: lerobot
  lerobot:
    path: ""                              # the dataset root: --set data.lerobot.path=DIR
    static_key: observation.images.top    # camera feature -> MDT's static image
    gripper_key: observation.images.wrist # camera feature -> MDT's wrist image (may equal static_key)
    state_key: observation.state          # vector feature -> robot_obs ("" = zeros)
    action_key: action                    # vector feature -> actions (in the dataset's units)
    state_indices: []                     # entries of the state to use, in order ([] = all)
    action_indices: []                    # entries of the action to use ([] = all; at most model.action_dim)
    lang_fraction: 1.0                    # share of task runs keeping the task string (0.01 ~ CALVIN's 1 %)
    split_seed: 0
    goal_mode: final                      # final: the episode's last frame; geometric: CALVIN's sampler
    holdout_episodes: []                  # e.g. [0, 7]: kept out of training, scored by the evaluation
    eval_windows: 64
    action_norm: MIN_MAX                  # lerobot's names: MIN_MAX (to [-1, 1]), MEAN_STD, IDENTITY
    state_norm: MEAN_STD
    stats_source: auto                    # auto: meta/stats.json when present, else the training episodes
train:
  max_steps: 300
  batch_vis: 16
  batch_lang: 16
  lr: 3.0e-4
  warmup_steps: 20
  checkpoint_every: 100
  log_every: 25
eval:
  seed: 0
