"""The official CALVIN simulator (`calvin_env`, mees/calvin_env) behind the EnvAdapter contract.

`calvin_env` is optional and imported lazily, only when an adapter is built: this module (its
config, the symbolic -> physical reset, the instruction loader) works without it. Install it
from a git clone (README "Official CALVIN"); the env reads its checkout's git HEAD.

Built like CALVIN's dataset-free recipe (docs/calvin.md, "Hydra composition (dataset-free)"): compose
`conf/config_data_collection.yaml` with `cameras=static_and_gripper` (no tactile sensor, so no
tacto), `env.use_vr=false`, `env.show_gui=false`, `env.use_scene_info=true` and `env.use_egl`
from the config (EGL on a GPU; False = pybullet's CPU TinyRenderer). The task oracle is
calvin_env's own `Tasks`, instantiated from the checkout's `conf/tasks/new_playtable_tasks.yaml`
(byte-identical to the calvin repo's copy, docs/calvin.md, "Task oracle from the checkout"): no port of the tests.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from platform.calvin.sequences import initial_condition_seed
from platform.config.calvin import CalvinEnvConfig
from platform.envs.base import EnvAdapter

# evaluation/utils.py: get_env_state_for_initial_condition (docs/calvin.md, "Scene reset from a symbolic state")
NEUTRAL_ROBOT_OBS = np.array(
    [0.02586889, -0.2313129, 0.5712808, 3.09045411, -0.02908596, 1.50013585, 0.07999963,
     -1.21779124, 1.03987629, 2.11978254, -2.34205014, -0.87015899, 1.64119093, 0.55344928, 1.0])
BLOCK_SLIDER_LEFT = np.array([-2.40851662e-01, 9.24044687e-02, 4.60990009e-01])
BLOCK_SLIDER_RIGHT = np.array([7.03416330e-02, 9.24044687e-02, 4.60990009e-01])
BLOCK_TABLE = (np.array([5.00000896e-02, -1.20000177e-01, 4.59990009e-01]),
               np.array([2.29995412e-01, -1.19995140e-01, 4.59990010e-01]))
BLOCK_YAW_RANGE = (np.pi / 2 - np.pi / 8, np.pi / 2 + np.pi / 8)


def calvin_reset_state(symbolic: dict, seed: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(robot_obs (15,), scene_obs (24,)) for a symbolic initial state, as CALVIN builds them.

    CALVIN's get_env_state_for_initial_condition: the neutral robot pose; slider left 0.28,
    drawer open 0.22, lightbulb on => switch 0.088; table blocks on two fixed spots shuffled
    under the state's FNV-1 seed, slider blocks on fixed spots, each yaw uniform in
    pi/2 +- pi/8, all drawn from one legacy numpy stream in CALVIN's order. Block slots are
    red, blue, pink (scene D's order). `seed` defaults to CALVIN's hash of the state.
    """
    rng = np.random.RandomState(initial_condition_seed(symbolic) if seed is None else seed)
    table = list(BLOCK_TABLE)
    rng.shuffle(table)
    so = np.zeros(24)
    so[0] = 0.28 if symbolic["slider"] == "left" else 0.0
    so[1] = 0.22 if symbolic["drawer"] == "open" else 0.0
    so[3] = 0.088 if symbolic["lightbulb"] == 1 else 0.0
    so[4] = symbolic["lightbulb"]
    so[5] = symbolic["led"]
    spots = {"slider_right": BLOCK_SLIDER_RIGHT, "slider_left": BLOCK_SLIDER_LEFT}
    # table spot per block exactly as CALVIN assigns it (blue takes spot 1 only if red is on
    # the table; pink always takes spot 1)
    table_spot = {"red": 0, "blue": 1 if symbolic["red_block"] == "table" else 0, "pink": 1}
    for k, color in enumerate(("red", "blue", "pink")):
        where = symbolic[f"{color}_block"]
        so[6 + 6 * k: 9 + 6 * k] = spots[where] if where in spots else table[table_spot[color]]
        so[11 + 6 * k] = rng.uniform(*BLOCK_YAW_RANGE)
    return NEUTRAL_ROBOT_OBS.copy(), so


def load_val_instructions(path: str | Path) -> dict[str, str]:
    """{task: sentence} from new_playtable_validation.yaml or an embeddings.npy (first sentence)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"CALVIN validation annotations not found: {path}")
    if path.suffix == ".npy":
        from platform.data.errors import load_pickled_npy

        data = load_pickled_npy(path, "a pickled dict {task: {'ann': [...]}}")
        if not isinstance(data, dict):
            raise ValueError(f"{path}: expected a pickled dict {{task: {{'ann': [...]}}}}")
        out = {}
        for task, entry in data.items():
            if not isinstance(entry, dict) or not entry.get("ann"):
                raise ValueError(f"{path}: task {task!r} has no 'ann' sentences")
            out[str(task)] = str(entry["ann"][0])  # CALVIN uses the first sentence
        return out
    import yaml

    data = yaml.safe_load(path.read_text()) or {}
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a mapping task -> [sentences]")
    out = {}
    for task, sents in data.items():
        sents = [sents] if isinstance(sents, str) else list(sents or [])
        if not sents:
            raise ValueError(f"{path}: task {task!r} has no sentence")
        out[str(task)] = str(sents[0])
    return out


def calvin_env_root(cfg: CalvinEnvConfig) -> Path:
    """The calvin_env checkout: cfg.root, else the folder above the importable package."""
    if cfg.root:
        root = Path(cfg.root).expanduser()
    else:
        import calvin_env

        if getattr(calvin_env, "__file__", None) is None:
            # a folder named calvin_env on sys.path shadows the install (docs/calvin.md, "Folder named calvin_env on sys.path")
            raise ImportError("`import calvin_env` found a namespace folder, not the package; run "
                              "from another directory or set eval.calvin_env.root")
        root = Path(calvin_env.__file__).resolve().parents[1]
    if not (root / "conf" / "config_data_collection.yaml").is_file():
        raise FileNotFoundError(f"{root}: not a calvin_env checkout (no conf/config_data_collection.yaml)")
    return root


def require_git_checkout(root: Path) -> Path:
    """The `.git` of the checkout `root` lies in (it or a folder above); FileNotFoundError
    otherwise. calvin_env's Hydra config records the checkout's git HEAD through GitPython,
    which fails deep inside Hydra (InvalidGitRepositoryError) for a copied folder."""
    for folder in (root, *root.parents):
        if (folder / ".git").exists():  # a folder, or a file for worktrees and submodules
            return folder / ".git"
    raise FileNotFoundError(
        f"{root}: calvin_env is not a git checkout (no .git in it or any folder above); its "
        "Hydra config reads the checkout's git HEAD, so a copy without .git fails inside Hydra. "
        "Clone it: git clone https://github.com/mees/calvin_env (README, 'Official CALVIN')")


class CalvinEnvAdapter(EnvAdapter):
    """calvin_env's PlayTableSimEnv with our observation dict and CALVIN's reset from symbols."""

    def __init__(self, cfg: CalvinEnvConfig | None = None) -> None:
        """Compose calvin_env's Hydra config and build the env and its task oracle."""
        import hydra
        from hydra import compose, initialize_config_dir
        from omegaconf import OmegaConf

        self.cfg = cfg or CalvinEnvConfig()
        root = calvin_env_root(self.cfg)
        require_git_checkout(root)
        overrides = ["cameras=static_and_gripper", f"scene={self.cfg.scene}",
                     f"env.use_egl={str(self.cfg.use_egl).lower()}", "env.show_gui=false",
                     "env.use_vr=false", "env.use_scene_info=true"]
        from hydra.core.global_hydra import GlobalHydra

        GlobalHydra.instance().clear()  # another Hydra app in this process must not interfere
        with initialize_config_dir(config_dir=str(root / "conf"), version_base=None):
            composed = compose(config_name="config_data_collection.yaml", overrides=overrides)
        self.env = hydra.utils.instantiate(composed.env)
        self.oracle = hydra.utils.instantiate(
            OmegaConf.load(root / "conf" / "tasks" / "new_playtable_tasks.yaml"))
        self._obs: dict | None = None

    @staticmethod
    def _convert(obs: dict) -> dict:
        """calvin_env's nested obs -> rgb_static, rgb_gripper, robot_obs, scene_obs."""
        return {"rgb_static": np.asarray(obs["rgb_obs"]["rgb_static"], dtype=np.uint8),
                "rgb_gripper": np.asarray(obs["rgb_obs"]["rgb_gripper"], dtype=np.uint8),
                "robot_obs": np.asarray(obs["robot_obs"], dtype=np.float32),
                "scene_obs": np.asarray(obs["scene_obs"], dtype=np.float32)}

    def reset(self, seed: int | None = None, state: dict[str, Any] | None = None) -> dict:
        """Reset to {"symbolic": ...} (CALVIN's eval reset; `seed` overrides the state's hash),
        to {"robot_obs", "scene_obs"}, or (state None) to calvin_env's own random scene."""
        if state is None:
            obs = self.env.reset()
        elif "symbolic" in state:
            robot_obs, scene_obs = calvin_reset_state(state["symbolic"], seed)
            obs = self.env.reset(robot_obs=robot_obs, scene_obs=scene_obs)
        else:
            robot_obs = np.asarray(state.get("robot_obs", NEUTRAL_ROBOT_OBS), dtype=np.float64)
            scene_obs = np.asarray(state["scene_obs"], dtype=np.float64)
            if robot_obs.shape != (15,) or scene_obs.shape != (24,):
                raise ValueError(f"state shapes must be robot_obs (15,), scene_obs (24,); got "
                                 f"{robot_obs.shape}, {scene_obs.shape}")
            obs = self.env.reset(robot_obs=robot_obs, scene_obs=scene_obs)
        self._obs = self._convert(obs)
        return self._obs

    def step(self, action: np.ndarray, *, render: bool = True) -> tuple[dict, dict]:
        """One 7-d relative action (gripper exactly -1 or +1, as calvin_env asserts).

        render=False skips both cameras (zero images, as PlayTableEnv.step): the physics is
        PlayTableSimEnv.step's own non-VR path (apply_action, action_repeat substeps,
        scene.step), and rendering has no side effect on it, so states match render=True.
        """
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (7,) or a[6] not in (-1.0, 1.0):
            raise ValueError(f"action must be (7,) with gripper -1 or +1, got {a.tolist()}")
        if render:
            obs, _reward, _done, info = self.env.step(a)  # old gym 4-tuple
            self._obs = self._convert(obs)
            return self._obs, info
        env = self.env
        if env.use_vr:
            raise ValueError("step(render=False) needs env.use_vr=false")
        env.robot.apply_action(a)
        for _ in range(env.action_repeat):
            env.p.stepSimulation(physicsClientId=env.cid)
        env.scene.step()  # buttons/switches -> lights, after the substeps as in calvin_env
        blank = {f"rgb_{cam.name}": np.zeros((cam.height, cam.width, 3), np.uint8)
                 for cam in env.cameras}
        self._obs = self._convert({"rgb_obs": blank, **env.get_state_obs()})
        return self._obs, env.get_info()

    def get_obs(self) -> dict:
        """The current observation with both cameras rendered (e.g. after render=False steps)."""
        self._obs = self._convert(self.env.get_obs())
        return self._obs

    def get_info(self) -> dict:
        """calvin_env's info dict (robot_info, scene_info): what its Tasks oracle reads."""
        return self.env.get_info()

    def close(self) -> None:
        """Drop the env; its __del__ disconnects once (calling env.close() as well would
        disconnect a later env of this process that reuses client id 0; docs/calvin.md, "pybullet client ids")."""
        self.env = None


@dataclass(frozen=True)
class CalvinEnvFactory:
    """Builds (CalvinEnvAdapter, calvin_env Tasks) inside an eval worker (picklable)."""

    cfg: CalvinEnvConfig

    def __call__(self) -> tuple[CalvinEnvAdapter, Any]:
        """A fresh adapter and its oracle."""
        env = CalvinEnvAdapter(self.cfg)
        return env, env.oracle
