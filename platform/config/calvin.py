"""Config sections of the CALVIN benchmark: the dataset reader and the official simulator.

Config-only (dataclasses and their checks): reading a config imports no reader or simulator.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

# how a goal frame's offset from the observation is drawn (platform/data/goal_sampling.py)
GOAL_OFFSET_MODES = ("paper", "authors")
# how a reader of segmented episodes (LIBERO demos, LeRobot episodes) picks a window's goal
GOAL_MODES = ("final", "geometric")  # the segment's last frame, or CALVIN's goal sampler


def episode_window_checks(cfg: Any) -> tuple[tuple[str, bool, str], ...]:
    """(key, ok, why) of the goal and window options the LIBERO and LeRobot sections share."""
    return (
        ("goal_mode", cfg.goal_mode in GOAL_MODES, f"must be one of {GOAL_MODES}"),
        ("goal_offset_mode", cfg.goal_offset_mode in GOAL_OFFSET_MODES, f"must be one of {GOAL_OFFSET_MODES}"),
        ("goal_p", 0.0 < cfg.goal_p <= 1.0, "must be in (0, 1]"),
        ("goal_max", 1 <= cfg.goal_min <= cfg.goal_max, "must be >= goal_min >= 1"),
        ("action_chunk", cfg.action_chunk >= 1, "must be >= 1"),
        ("foresight", cfg.foresight >= 0, "must be >= 0"),
    )


@dataclass
class CalvinDataConfig:
    """Where a CALVIN-format split lives and how windows are cut from it."""

    path: str = ""  # split root that contains `training/` and `validation/`
    split: str = "training"  # sub-folder of `path` to read
    action_chunk: int = 10  # T, actions per window (paper: 10)
    foresight: int = 3  # v, frames ahead of t for the MGF target (paper: 3)
    goal_p: float = 0.1  # geometric p of the goal offset (paper: 0.1)
    goal_min: int = 20  # goal offset bounds j in [goal_min, goal_max] (paper: [20, 50])
    goal_max: int = 50
    goal_offset_mode: str = "paper"  # "paper": j from t; "authors": T + 1 + geometric, 31-60
    lang_folder: str = "lang_annotations"  # or e.g. "lang_clip_resnet50"; "" = no language
    lang_required: bool = True  # False: a missing or empty auto_lang_ann.npy means zero annotations
    use_cache: bool = True  # read from the memory-mapped cache (False: one npz per frame)
    cache_dir: str = ""  # "" = <path>/.cache_<split>
    cache_progress_every: int = 10_000  # print conversion progress every N frames
    cache_workers: int = 4  # at most this many processes for the one-time conversion (one per usable core, >= 2,000 frames each); also threads that stat the files

    def __post_init__(self) -> None:
        modes = GOAL_OFFSET_MODES
        checks = (  # (field, condition, requirement); evaluated in order, first failure raises
            ("path", lambda: isinstance(self.path, str), "must be a str"),
            ("split", lambda: isinstance(self.split, str) and self.split, "must be a non-empty str"),
            ("action_chunk", lambda: _is_int(self.action_chunk) and self.action_chunk >= 1, "must be an int >= 1"),
            ("foresight", lambda: _is_int(self.foresight) and self.foresight >= 0, "must be an int >= 0"),
            ("goal_p", lambda: _is_num(self.goal_p) and 0.0 < self.goal_p <= 1.0, "must be in (0, 1]"),
            ("goal_min", lambda: _is_int(self.goal_min) and self.goal_min >= 1, "must be an int >= 1"),
            ("goal_max", lambda: _is_int(self.goal_max) and self.goal_max >= self.goal_min, "must be an int >= goal_min"),
            ("goal_offset_mode", lambda: self.goal_offset_mode in modes, f"must be one of {modes}"),
            ("goal_max", lambda: self.goal_offset_mode != "authors" or self.goal_max > self.goal_min, "must exceed goal_min in 'authors' mode"),
            ("lang_folder", lambda: isinstance(self.lang_folder, str), "must be a str"),
            ("lang_required", lambda: isinstance(self.lang_required, bool), "must be a bool"),
            ("use_cache", lambda: isinstance(self.use_cache, bool), "must be a bool"),
            ("cache_dir", lambda: isinstance(self.cache_dir, str), "must be a str"),
            ("cache_progress_every", lambda: _is_int(self.cache_progress_every) and self.cache_progress_every >= 1, "must be an int >= 1"),
            ("cache_workers", lambda: _is_int(self.cache_workers) and self.cache_workers >= 1, "must be an int >= 1"),
        )  # fmt: skip
        for field, ok, why in checks:
            if not ok():
                raise ValueError(f"CalvinDataConfig.{field} {why}, got {getattr(self, field)!r}")


@dataclass
class CalvinEnvConfig:
    """How to build the official calvin_env for evaluation (eval.calvin_env.*)."""

    root: str = ""  # calvin_env checkout (has conf/); "" = the one `import calvin_env` finds
    scene: str = "calvin_scene_D"  # CALVIN evaluates every split on env D
    use_egl: bool = False  # True: EGL rendering (GPU); False: CPU TinyRenderer (~10 steps/s)
    # validation sentences: new_playtable_validation.yaml (calvin repo, conf/annotations) or a
    # split's validation/lang_annotations/embeddings.npy; "" = that file of data.calvin.path
    # when training on CALVIN data, else the play table's VAL_INSTRUCTIONS (not all CALVIN's)
    annotations: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.scene, str) or not self.scene.startswith("calvin_scene_"):
            raise ValueError(f"scene must be a calvin_env scene like 'calvin_scene_D', got {self.scene!r}")


def _is_int(x: object) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _is_num(x: object) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)
