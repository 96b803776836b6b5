"""Config sections of the built-in pybullet play table (modelled on CALVIN's PlayTableSimEnv):
the simulator (`env`) and the play-data collection (`data.collect`). Config-only."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any


@dataclass
class PlayTableConfig:
    """Plain-typed settings of the play table; every field can be set from YAML.

    image_size_static: side of the square static-camera image (CALVIN: 200).
    image_size_gripper: side of the square wrist-camera image (CALVIN: 84).
    simple_visuals: draw the robot with boxes/cylinders instead of meshes (render cost is
        dominated by mesh triangles on TinyRenderer).
    control_freq: env steps per second (CALVIN: 30).
    sim_freq: physics steps per second (CALVIN: 240); must be a multiple of control_freq.
    max_rel_pos: metres per unit of relative position action (CALVIN: 0.02).
    max_rel_orn: radians per unit of relative orientation action (CALVIN: 0.05).
    static_fov: vertical field of view of the static camera, degrees.
    gripper_fov: vertical field of view of the wrist camera, degrees (CALVIN: 75).
    ik_iterations: pybullet IK iterations per step.
    block_size: edge of the three cubes, metres.
    block_mass: mass of each cube, kg.
    asset_dir: folder for generated URDFs; "" means tempdir/mdt_playtable_assets.
    task_set: "articulated" (the 8 drawer/slider/light tasks, the default and the foundation's
        scene) or "all" (CALVIN's 34 tasks: blocks on CALVIN-style spots, open-top cabinet).
    """

    image_size_static: int = 200
    image_size_gripper: int = 84
    simple_visuals: bool = True
    control_freq: int = 30
    sim_freq: int = 240
    max_rel_pos: float = 0.02
    max_rel_orn: float = 0.05
    static_fov: float = 12.0
    gripper_fov: float = 75.0
    ik_iterations: int = 20
    block_size: float = 0.05
    block_mass: float = 0.5
    asset_dir: str = ""
    task_set: str = "articulated"

    def __post_init__(self) -> None:
        """Validate types and ranges; raise ValueError naming the field and value."""
        for f in fields(self):
            v = getattr(self, f.name)
            want = {"int": int, "float": float, "bool": bool, "str": str}[str(f.type)]
            if want is float and isinstance(v, int) and not isinstance(v, bool):
                v = float(v)
                setattr(self, f.name, v)
            if want is int and isinstance(v, bool) or not isinstance(v, want):
                raise ValueError(f"PlayTableConfig.{f.name} must be {want.__name__}, got {v!r}")
        for name in ("image_size_static", "image_size_gripper"):
            v = getattr(self, name)
            if not 8 <= v <= 1024:
                raise ValueError(f"PlayTableConfig.{name} must be in [8, 1024], got {v!r}")
        for name in ("control_freq", "sim_freq", "ik_iterations"):
            if getattr(self, name) < 1:
                raise ValueError(f"PlayTableConfig.{name} must be >= 1, got {getattr(self, name)!r}")
        if self.sim_freq % self.control_freq != 0:
            raise ValueError(
                f"PlayTableConfig.sim_freq must be a multiple of control_freq, got {self.sim_freq!r}"
            )
        for name in ("max_rel_pos", "max_rel_orn", "block_size", "block_mass"):
            if not getattr(self, name) > 0:
                raise ValueError(f"PlayTableConfig.{name} must be > 0, got {getattr(self, name)!r}")
        if not 0.02 <= self.block_size <= 0.08:
            raise ValueError(f"PlayTableConfig.block_size must be in [0.02, 0.08], got {self.block_size!r}")
        if self.task_set not in ("articulated", "all"):
            raise ValueError(f"PlayTableConfig.task_set must be 'articulated' or 'all', got {self.task_set!r}")
        for name in ("static_fov", "gripper_fov"):
            if not 1.0 <= getattr(self, name) <= 170.0:
                raise ValueError(f"PlayTableConfig.{name} must be in [1, 170], got {getattr(self, name)!r}")

    def to_dict(self) -> dict[str, Any]:
        """Return the fields as a plain dict (YAML-friendly)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PlayTableConfig:
        """Build from a dict, rejecting unknown keys."""
        known = {f.name for f in fields(cls)}
        bad = set(d) - known
        if bad:
            raise ValueError(f"PlayTableConfig: unknown field(s) {sorted(bad)}")
        return cls(**d)


@dataclass
class CollectConfig:
    """Play-data collection on the built-in play table (skipped for real datasets)."""

    frames_train: int = 6000  # total frames of play in `training/`
    frames_val: int = 0  # frames in `validation/` (0: none)
    parts: int = 2  # collection parts, run in parallel as Ray tasks
    lang_fraction: float = 0.01  # labelled windows per frame; CALVIN has about 1 %
    tasks_per_episode: int = 8  # tasks chained into one unsegmented episode
    home_prob: float = 0.0  # chance of returning near the reset pose between tasks
    action_noise: float = 0.0  # DART-style noise on executed expert actions (labels stay clean)
    seed: int = 0

    def __post_init__(self) -> None:
        if self.frames_train < 100:
            raise ValueError(f"frames_train must be >= 100, got {self.frames_train}")
        if self.frames_val < 0:
            raise ValueError(f"frames_val must be >= 0, got {self.frames_val}")
        if self.parts < 1:
            raise ValueError(f"parts must be >= 1, got {self.parts}")
        if not 0.0 <= self.lang_fraction <= 1.0:
            raise ValueError(f"lang_fraction must be in [0, 1], got {self.lang_fraction}")
        if self.tasks_per_episode < 1:
            raise ValueError(f"tasks_per_episode must be >= 1, got {self.tasks_per_episode}")
        if not 0.0 <= self.home_prob <= 1.0:
            raise ValueError(f"home_prob must be in [0, 1], got {self.home_prob}")
        if not 0.0 <= self.action_noise <= 1.0:
            raise ValueError(f"action_noise must be in [0, 1], got {self.action_noise}")
