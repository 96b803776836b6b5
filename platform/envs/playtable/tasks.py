"""Task oracle and symbolic layer of the play table, following CALVIN's task definitions.

Tasks are entries of a registry (`TASK_SPECS`): each has a check on (start_info, end_info),
a category and symbolic precondition/effect. CALVIN's 26 block tasks (rotate, push, lift,
place, stack) can be added later as further `TaskSpec`s that read `info["blocks"]` (poses,
velocities, contact lists) without touching the oracle.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from platform.envs.playtable import scene as S

Info = dict
Symbolic = dict


def move_door_rel(joint: str, threshold: float) -> Callable[[Info, Info], bool]:
    """CALVIN's move_door_rel: the joint moved by more than threshold (sign gives direction)."""
    def check(start: Info, end: Info) -> bool:
        d = end["joints"][joint] - start["joints"][joint]
        return d > threshold if threshold > 0 else d < threshold
    return check


def toggle_light(light: str, s0: int, s1: int) -> Callable[[Info, Info], bool]:
    """CALVIN's toggle_light: the light's logical_state went from s0 to s1."""
    def check(start: Info, end: Info) -> bool:
        return (start["lights"][light]["logical_state"] == s0
                and end["lights"][light]["logical_state"] == s1)
    return check


@dataclass(frozen=True)
class TaskSpec:
    """One task: success test, category (for sequence building) and symbolic rule."""

    name: str
    check: Callable[[Info, Info], bool]
    category: str
    precondition: dict = field(default_factory=dict)
    effect: dict = field(default_factory=dict)


# Thresholds from CALVIN's new_playtable_tasks.yaml (calvin.md 2.1).
TASK_SPECS: dict[str, TaskSpec] = {t.name: t for t in (
    TaskSpec("open_drawer", move_door_rel("base__drawer", 0.12), "drawer", {"drawer": "closed"}, {"drawer": "open"}),
    TaskSpec("close_drawer", move_door_rel("base__drawer", -0.12), "drawer", {"drawer": "open"}, {"drawer": "closed"}),
    TaskSpec("move_slider_left", move_door_rel("base__slide", 0.15), "slider", {"slider": "right"}, {"slider": "left"}),
    TaskSpec("move_slider_right", move_door_rel("base__slide", -0.15), "slider", {"slider": "left"}, {"slider": "right"}),
    TaskSpec("turn_on_led", toggle_light("led", 0, 1), "led", {"led": 0}, {"led": 1}),
    TaskSpec("turn_off_led", toggle_light("led", 1, 0), "led", {"led": 1}, {"led": 0}),
    TaskSpec("turn_on_lightbulb", toggle_light("lightbulb", 0, 1), "lightbulb", {"lightbulb": 0}, {"lightbulb": 1}),
    TaskSpec("turn_off_lightbulb", toggle_light("lightbulb", 1, 0), "lightbulb", {"lightbulb": 1}, {"lightbulb": 0}),
)}

TASKS: tuple[str, ...] = tuple(TASK_SPECS)
TASK_CATEGORIES: dict[str, tuple[str, ...]] = {}
for _t in TASK_SPECS.values():
    TASK_CATEGORIES[_t.category] = TASK_CATEGORIES.get(_t.category, ()) + (_t.name,)
PRECONDITIONS: dict[str, dict] = {n: dict(t.precondition) for n, t in TASK_SPECS.items()}
EFFECTS: dict[str, dict] = {n: dict(t.effect) for n, t in TASK_SPECS.items()}

# Symbolic value domains of the articulated part of CALVIN's symbolic state (calvin.md 2.2).
SYMBOLIC_DOMAINS: dict[str, tuple] = {"led": (0, 1), "lightbulb": (0, 1), "slider": ("right", "left"),
                                      "drawer": ("closed", "open")}


class TaskOracle:
    """Decides which tasks happened between two get_info() snapshots (CALVIN's Tasks)."""

    def __init__(self, tasks: tuple[str, ...] | list[str] = TASKS) -> None:
        """Use the given subset of registered tasks."""
        unknown = [t for t in tasks if t not in TASK_SPECS]
        if unknown:
            raise ValueError(f"unknown task(s): {unknown}")
        self.tasks = tuple(tasks)

    def get_task_info(self, start_info: Info, end_info: Info) -> set[str]:
        """All tasks whose success test holds from start_info to end_info."""
        return {t for t in self.tasks if TASK_SPECS[t].check(start_info, end_info)}

    def get_task_info_for_set(self, start_info: Info, end_info: Info, tasks: set[str] | list[str]) -> set[str]:
        """Like get_task_info, restricted to `tasks`."""
        return {t for t in tasks if t in TASK_SPECS and TASK_SPECS[t].check(start_info, end_info)}


def info_from_scene_obs(scene_obs: np.ndarray) -> Info:
    """Minimal info dict (joints, lights) from a scene_obs, enough for the articulated tasks."""
    so = np.asarray(scene_obs, dtype=np.float64)
    return {"scene_obs": so,
            "joints": {n: float(so[i]) for i, n in enumerate(S.SCENE_JOINTS)},
            "lights": {"lightbulb": {"logical_state": int(round(so[4]))},
                       "led": {"logical_state": int(round(so[5]))}}}


def is_applicable(task: str, sym: Symbolic) -> bool:
    """True when every precondition of task holds in the symbolic state."""
    return all(sym.get(k) == v for k, v in PRECONDITIONS[task].items())


def apply_task(task: str, sym: Symbolic) -> Symbolic:
    """Symbolic state after task (raises ValueError if not applicable)."""
    if not is_applicable(task, sym):
        raise ValueError(f"task {task!r} is not applicable in {sym}")
    out = dict(sym)
    out.update(EFFECTS[task])
    return out


def all_initial_states() -> list[Symbolic]:
    """Every combination of the articulated symbolic values (16 states)."""
    keys = list(SYMBOLIC_DOMAINS)
    return [dict(zip(keys, vals, strict=True)) for vals in itertools.product(*SYMBOLIC_DOMAINS.values())]


def random_symbolic_state(rng: np.random.Generator) -> Symbolic:
    """A uniformly drawn symbolic state."""
    states = all_initial_states()
    return states[int(rng.integers(len(states)))]


def sample_block_poses(rng: np.random.Generator, n: int = 3) -> np.ndarray:
    """(n, 6) block poses on the free desk area, pairwise at least BLOCK_MIN_DIST apart."""
    (x0, x1), (y0, y1) = S.BLOCK_REGION
    z = S.DESK_TOP_Z + 0.025 + 0.0005
    for _ in range(1000):
        xy = np.stack([rng.uniform(x0, x1, n), rng.uniform(y0, y1, n)], axis=1)
        d = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.eye(n) * 9
        if d.min() >= S.BLOCK_MIN_DIST:
            break
    # CALVIN's eval draws yaw from pi/2 +- pi/8 (calvin.md 2.3)
    yaw = rng.uniform(np.pi / 2 - np.pi / 8, np.pi / 2 + np.pi / 8, n)
    out = np.zeros((n, 6))
    out[:, :2] = xy
    out[:, 2] = z
    out[:, 5] = (yaw + np.pi) % (2 * np.pi) - np.pi
    return out


def scene_obs_from_symbolic(sym: Symbolic, rng: np.random.Generator, jitter: bool = False) -> np.ndarray:
    """(24,) scene_obs realising sym (CALVIN 2.3: slider left 0.28, drawer open 0.22, bulb on =>
    switch 0.088); jitter=True perturbs joints a little inside their symbolic value."""
    so = np.zeros(24)
    so[0] = 0.28 if sym["slider"] == "left" else 0.0
    so[1] = 0.22 if sym["drawer"] == "open" else 0.0
    so[3] = 0.088 if sym["lightbulb"] else 0.0
    so[4] = float(sym["lightbulb"])
    so[5] = float(sym["led"])
    if jitter:
        so[0] += rng.uniform(-0.03, 0.0) if so[0] > 0 else rng.uniform(0.0, 0.03)
        so[1] += rng.uniform(-0.03, 0.0) if so[1] > 0 else rng.uniform(0.0, 0.02)
        so[3] += rng.uniform(-0.015, 0.0) if so[3] > 0 else rng.uniform(0.0, 0.015)
    so[6:24] = sample_block_poses(rng).reshape(-1)
    return so


def symbolic_from_scene_obs(scene_obs: np.ndarray) -> Symbolic:
    """Symbolic articulated state of a scene_obs (thresholds at the joint midpoints)."""
    so = np.asarray(scene_obs, dtype=np.float64)
    return {"led": int(round(so[5])), "lightbulb": int(round(so[4])),
            "slider": "left" if so[0] > 0.14 else "right",
            "drawer": "open" if so[1] > 0.11 else "closed"}
