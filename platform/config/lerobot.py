"""Config section of the LeRobot benchmark (`data.lerobot`): which dataset, how its features map
to MDT's inputs, and how windows, goals and language labels are drawn.

Config-only (a dataclass and its checks): reading a config imports neither pyarrow nor PyAV.
The format and the mapping are described in docs/lerobot.md, "Mapping to MDT's inputs".
"""

from __future__ import annotations

from dataclasses import dataclass

from platform.config.calvin import episode_window_checks

# the modes models/policy.py:norm_params implements (named here too: a config loads no torch)
NORM_MODES = ("IDENTITY", "MEAN_STD", "MIN_MAX")


@dataclass
class LeRobotDataConfig:
    """A local LeRobot-format dataset (v3.0 or v2.1) and its mapping to the Sample contract."""

    path: str = ""  # the dataset root, the folder holding meta/info.json
    # camera features (dtype video or image) that become MDT's static and wrist images; the
    # same key twice serves a one-camera dataset
    static_key: str = "observation.images.top"
    gripper_key: str = "observation.images.wrist"
    state_key: str = "observation.state"  # vector feature behind robot_obs; "" = zeros
    action_key: str = "action"  # vector feature behind the actions
    # entries of the state / action vector to use, in this order (() = all); the selection is
    # zero-padded to state_dim / action_dim, a longer one is an error
    state_indices: tuple[int, ...] = ()
    action_indices: tuple[int, ...] = ()
    state_dim: int = 15  # robot_obs size (filled from model.proprio_dim by finalize)
    action_dim: int = 7  # action size (filled from model.action_dim by finalize)
    episodes: tuple[int, ...] = ()  # episode indices to read (() = all)
    holdout_episodes: tuple[int, ...] = ()  # never trained on; the offline evaluation uses them
    lang_fraction: float = 1.0  # share of task runs per task keeping its instruction (0.01 ~ CALVIN)
    split_seed: int = 0  # which runs keep their label (a permutation per task string)
    goal_mode: str = "final"  # "final": the episode's last frame; "geometric": CALVIN's
    goal_p: float = 0.1  # only for goal_mode "geometric"
    goal_min: int = 20
    goal_max: int = 50
    goal_offset_mode: str = "paper"
    action_chunk: int = 10  # T (filled from the model by finalize)
    foresight: int = 3  # v, MGF target offset (filled from the model)
    # resize frames once, when the cache is built, to image_size_static / image_size_gripper
    # (filled from the model's sizes by finalize); False keeps the dataset's own frames
    resize: bool = True
    image_size_static: int = 0  # 0 = the dataset's frame size
    image_size_gripper: int = 0
    tolerance_s: float = 1e-4  # max distance of a decoded frame from its timestamp (lerobot's)
    eval_windows: int = 64  # windows scored by the offline evaluation
    # how the policy normalises actions and state, LeRobot's names (docs/lerobot.md,
    # "Normalisation"): MIN_MAX maps [min, max] to [-1, 1] (the diffusion sampler's range),
    # MEAN_STD to zero mean and unit std, IDENTITY leaves data already in [-1, 1] as stored
    action_norm: str = "MIN_MAX"
    state_norm: str = "MEAN_STD"
    # where the statistics come from: "auto" = meta/stats.json when it holds the feature, else
    # computed from the training episodes; "episodes" = always computed from them
    stats_source: str = "auto"
    use_cache: bool = True  # decoded frames in a memory-mapped cache (False: decode into RAM)
    cache_dir: str = ""  # "" = <path>/.cache_lerobot

    def __post_init__(self) -> None:
        checks = (
            ("path", isinstance(self.path, str), "must be a str"),
            ("static_key", bool(self.static_key), "must name a camera feature"),
            ("gripper_key", bool(self.gripper_key), "must name a camera feature"),
            ("action_key", bool(self.action_key), "must name a vector feature"),
            ("state_indices", all(i >= 0 for i in self.state_indices), "must be >= 0"),
            ("action_indices", all(i >= 0 for i in self.action_indices), "must be >= 0"),
            ("state_dim", self.state_dim >= 1, "must be >= 1"),
            ("action_dim", self.action_dim >= 1, "must be >= 1"),
            ("lang_fraction", 0.0 <= self.lang_fraction <= 1.0, "must be in [0, 1]"),
            ("image_size_static", self.image_size_static >= 0, "must be >= 0"),
            ("image_size_gripper", self.image_size_gripper >= 0, "must be >= 0"),
            ("tolerance_s", self.tolerance_s > 0, "must be > 0"),
            ("eval_windows", self.eval_windows >= 1, "must be >= 1"),
            ("action_norm", self.action_norm in NORM_MODES, f"must be one of {list(NORM_MODES)}"),
            ("state_norm", self.state_norm in NORM_MODES, f"must be one of {list(NORM_MODES)}"),
            ("stats_source", self.stats_source in ("auto", "episodes"), "must be 'auto' or 'episodes'"),
        )
        for name, ok, why in checks + episode_window_checks(self):
            if not ok:
                raise ValueError(f"LeRobotDataConfig.{name} {why}, got {getattr(self, name)!r}")
        if self.episodes and set(self.holdout_episodes) - set(self.episodes):
            raise ValueError("LeRobotDataConfig.holdout_episodes must be among episodes, got "
                             f"{sorted(set(self.holdout_episodes) - set(self.episodes))}")
