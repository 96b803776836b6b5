"""Config sections of the LIBERO benchmark: demonstration reader, simulator and evaluation.

Config-only (dataclasses and their checks): reading a config imports neither h5py nor LIBERO.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from platform.config.calvin import episode_window_checks

RENDERERS = ("egl", "osmesa")  # MUJOCO_GL back-ends that run headless


@dataclass
class LiberoDataConfig:
    """Where LIBERO demonstration files live and how windows and labels are drawn from them."""

    path: str = ""  # a folder of <task>_demo.hdf5 files (searched recursively) or one file
    suite: str = ""  # the suite the files belong to (evaluation default), e.g. libero_object
    pattern: str = "*.hdf5"  # file glob below `path`
    lang_fraction: float = 0.02  # paper: 1 of 50 demos per task labelled; pretraining study 0.1
    split_seed: int = 0  # which demos keep their label (a permutation per task)
    num_demos: int = 0  # 0: all; n: the first n demos of each task (pretraining study: 5 / 20)
    action_free: bool = False  # read no actions; train MGF + CLA only
    goal_mode: str = "final"  # "final": the demo's last frame (paper); "geometric": CALVIN's
    goal_p: float = 0.1  # only for goal_mode "geometric"
    goal_min: int = 20
    goal_max: int = 50
    goal_offset_mode: str = "paper"
    static_key: str = "agentview_rgb"
    gripper_key: str = "eye_in_hand_rgb"
    flip_images: bool = True  # official files store images upside down
    action_chunk: int = 10  # T (filled from the model by platform.config.finalize)
    foresight: int = 3  # v (filled from the model)
    use_cache: bool = True  # memory-mapped .npy cache beside the files (False: load into RAM)
    cache_dir: str = ""  # "" = <path>/.cache_libero (or beside a single file)

    def __post_init__(self) -> None:
        checks = (
            ("path", isinstance(self.path, str), "must be a str"),
            ("lang_fraction", 0.0 <= self.lang_fraction <= 1.0, "must be in [0, 1]"),
            ("num_demos", self.num_demos >= 0, "must be >= 0"),
        )
        for name, ok, why in checks + episode_window_checks(self):
            if not ok:
                raise ValueError(f"LiberoDataConfig.{name} {why}, got {getattr(self, name)!r}")


@dataclass
class LiberoEnvConfig:
    """How a LIBERO task env is built."""

    image_size: int = 128  # both cameras, square (LIBERO's datasets: 128 x 128)
    render: bool = True  # False: no camera observations (20-35 steps/s instead of 1.5-5)
    renderer: str = "egl"  # MUJOCO_GL: egl or osmesa (both Mesa llvmpipe on a CPU machine)
    # anti-aliasing off and a 1024 shadow map: ~30 % faster rendering, mean pixel difference
    # 2.3/255 against LIBERO's defaults (docs/libero.md, "Fast-render patch"); default off so
    # images match the datasets
    fast_render: bool = False
    settle_steps: int = 5  # zero actions after setting an initial state (LIBERO's evaluation)
    control_freq: int = 20
    horizon: int = 10_000  # robosuite's own episode cap; protocols apply the suite's limit
    config_dir: str = ""  # where LIBERO's config.yaml is written; "" = $LIBERO_CONFIG_PATH or
    #                       ~/.cache/mdt_platform/libero

    def __post_init__(self) -> None:
        if self.image_size < 8:
            raise ValueError(f"LiberoEnvConfig.image_size must be >= 8, got {self.image_size}")
        if self.renderer not in RENDERERS:
            raise ValueError(f"LiberoEnvConfig.renderer must be one of {RENDERERS}, got {self.renderer!r}")
        if self.settle_steps < 0:
            raise ValueError(f"LiberoEnvConfig.settle_steps must be >= 0, got {self.settle_steps}")


@dataclass
class LiberoEvalConfig:
    """LIBERO evaluation settings (eval.libero in an experiment config)."""

    suite: str = ""  # "" = data.libero.suite
    task_ids: tuple[int, ...] = ()  # () = every task of the suite
    rollouts_per_task: int = 20  # paper, Sec. LIBERO: "20 rollouts each"
    max_steps: int = 0  # 0 = the suite's limit (platform.envs.libero.MAX_STEPS)
    env: LiberoEnvConfig = field(default_factory=LiberoEnvConfig)

    def __post_init__(self) -> None:
        if isinstance(self.env, dict):
            self.env = LiberoEnvConfig(**self.env)
        if self.rollouts_per_task < 1:
            raise ValueError(f"rollouts_per_task must be >= 1, got {self.rollouts_per_task}")
        if self.max_steps < 0:
            raise ValueError(f"max_steps must be >= 0, got {self.max_steps}")
        if any(t < 0 for t in self.task_ids):
            raise ValueError(f"task_ids must be >= 0, got {self.task_ids}")
