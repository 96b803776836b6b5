"""Task oracle of the play table: CALVIN's 34 success tests on the play table's info dicts.

The 34 tasks of CALVIN's `new_playtable_tasks.yaml` (docs/calvin.md, "The 34 tasks and their success tests"). Every success test compares
`start_info` (taken when the subtask starts) with `end_info` (now), both from
`PlayTableEnv.get_info()`: joint positions, light states, block poses and velocities, and
contact lists of (body, link) names. CALVIN's link names are used as they are in our desk URDF
(`base_link` desk top, `plank_link` cabinet floor, `drawer_link` drawer), so no mapping is
needed. The tasks' symbolic rules and categories are CALVIN's own (platform/calvin/rules.py);
how a symbolic state becomes a scene is in platform/envs/playtable/states.py.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from platform.calvin import rules as R
from platform.envs.playtable import scene as S

Info = dict
ROBOT = "robot"
TABLE = "table"
BLOCK_NAMES = R.BLOCK_NAMES


# ---------------------------------------------------------------------------- success tests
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


def _bodies(contacts: list) -> set[str]:
    """Names of the bodies in a contact list of (body, link) pairs."""
    return {b for b, _ in contacts}


def _quat_matrix(q: np.ndarray) -> np.ndarray:
    """3x3 rotation matrix of a pybullet (x, y, z, w) quaternion."""
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def relative_euler_deg(q_start: np.ndarray, q_end: np.ndarray) -> np.ndarray:
    """Extrinsic xyz euler angles (degrees) of R_end * R_start^-1 (scipy's as_euler("xyz"))."""
    r = _quat_matrix(q_end) @ _quat_matrix(q_start).T
    y = -np.arcsin(np.clip(r[2, 0], -1.0, 1.0))
    return np.degrees([np.arctan2(r[2, 1], r[2, 2]), y, np.arctan2(r[1, 0], r[0, 0])])


def rotate_object(block: str, z_degrees: float, xy_threshold: float = 30.0, z_threshold: float = 180.0,
                  movement_threshold: float = 0.1) -> Callable[[Info, Info], bool]:
    """CALVIN's rotate_object: relative z rotation beyond z_degrees, little tilt, small
    displacement, and at the end the block touches something other than the robot."""
    def check(start: Info, end: Info) -> bool:
        b0, b1 = start["blocks"][block], end["blocks"][block]
        if not _bodies(b1["contacts"]) - {ROBOT}:
            return False
        if np.linalg.norm(np.asarray(b1["pos"]) - np.asarray(b0["pos"])) > movement_threshold:
            return False
        x, y, z = relative_euler_deg(b0["orn"], b1["orn"])
        if abs(x) >= xy_threshold or abs(y) >= xy_threshold:
            return False
        return z_degrees < z < z_threshold if z_degrees > 0 else -z_threshold < z < z_degrees
    return check


def push_object(block: str, x_direction: float) -> Callable[[Info, Info], bool]:
    """CALVIN's push_object: surface contacts other than the robot at start and end with
    start-contacts a subset of end-contacts, and the block moved beyond x_direction along x."""
    def check(start: Info, end: Info) -> bool:
        b0, b1 = start["blocks"][block], end["blocks"][block]
        c0 = {c for c in b0["contacts"] if c[0] != ROBOT}
        c1 = {c for c in b1["contacts"] if c[0] != ROBOT}
        if not (c0 and c1 and c0 <= c1):
            return False
        dx = float(b1["pos"][0] - b0["pos"][0])
        return dx > x_direction if x_direction > 0 else dx < x_direction
    return check


def lift_object(block: str, z_direction: float, surface_link: str) -> Callable[[Info, Info], bool]:
    """CALVIN's lift_object: raised by more than z_direction, the robot is the block's only
    contact at the end, and at the start it touched (table, surface_link)."""
    def check(start: Info, end: Info) -> bool:
        b0, b1 = start["blocks"][block], end["blocks"][block]
        return (float(b1["pos"][2] - b0["pos"][2]) > z_direction and _bodies(b1["contacts"]) == {ROBOT}
                and (TABLE, surface_link) in set(b0["contacts"]))
    return check


def place_object(dest_link: str) -> Callable[[Info, Info], bool]:
    """CALVIN's place_object: at start the robot holds exactly one body, a block touching only
    the robot; at the end the robot lets go and the block touches (table, dest_link)."""
    def check(start: Info, end: Info) -> bool:
        held = _bodies(start["robot"]["contacts"])
        if len(held) != 1:
            return False
        block = next(iter(held))
        if block not in start["blocks"] or block in _bodies(end["robot"]["contacts"]):
            return False
        return (_bodies(start["blocks"][block]["contacts"]) == {ROBOT}
                and (TABLE, dest_link) in set(end["blocks"][block]["contacts"]))
    return check


def _still(b: dict) -> bool:
    """CALVIN's velocity test of stack/unstack: linear and angular speed below 1."""
    return bool(np.all(np.abs(b["lin_vel"]) < 1) and np.all(np.abs(b["ang_vel"]) < 1))


def stack_objects(start: Info, end: Info) -> bool:
    """CALVIN's stack_objects: some block had no block contact at start, and at the end touches
    a block, touches only blocks, and is nearly still."""
    blocks = set(start["blocks"])
    for name in blocks:
        c0, c1 = _bodies(start["blocks"][name]["contacts"]), _bodies(end["blocks"][name]["contacts"])
        if not c0 & blocks and c1 & blocks and not c1 - blocks and _still(end["blocks"][name]):
            return True
    return False


def unstack_objects(start: Info, end: Info) -> bool:
    """CALVIN's unstack_objects: some block touched a block and only blocks at start (nearly
    still) and touches no block at the end."""
    blocks = set(start["blocks"])
    for name in blocks:
        c0, c1 = _bodies(start["blocks"][name]["contacts"]), _bodies(end["blocks"][name]["contacts"])
        if c0 & blocks and not c0 - blocks and not c1 & blocks and _still(start["blocks"][name]):
            return True
    return False


def push_object_into(src_link: str = "base_link", dest_link: str = "drawer_link") -> Callable[[Info, Info], bool]:
    """CALVIN's push_object_into: some block untouched by the robot at start and end whose only
    start contact is (table, src_link) and which touches (table, dest_link) at the end."""
    def check(start: Info, end: Info) -> bool:
        for name in start["blocks"]:
            c0, c1 = set(start["blocks"][name]["contacts"]), set(end["blocks"][name]["contacts"])
            if ROBOT in _bodies(c0) or ROBOT in _bodies(c1):
                continue
            if c0 == {(TABLE, src_link)} and (TABLE, dest_link) in c1:
                return True
        return False
    return check


@dataclass(frozen=True)
class TaskSpec:
    """One task: its success test, its family, and CALVIN's category and symbolic rules.

    category: our fine task family (drawer, slider, led, lightbulb, rotate, push, lift, place,
        stack, unstack, push_into_drawer); the play-table chain mode keeps two tasks of one
        family from following each other.
    calvin_category: CALVIN's task_categories id (1-11; docs/calvin.md, "Symbolic state"): rotate and push share
        1, the four light tasks share 8 (platform/calvin/rules.py).
    rules: CALVIN's (condition, effect) rules of the task (platform/calvin/rules.py).
    """

    name: str
    check: Callable[[Info, Info], bool]
    category: str

    @property
    def calvin_category(self) -> int:
        """CALVIN's category id of this task."""
        return R.TASK_CATEGORIES[self.name]

    @property
    def rules(self) -> tuple:
        """CALVIN's rules of this task."""
        return tuple(R.TASK_RULES[self.name])

    @property
    def precondition(self) -> dict:
        """The first rule's condition with single values (articulated tasks have one rule)."""
        return {k: v[0] for k, v in self.rules[0][0].items()}

    @property
    def effect(self) -> dict:
        """The first rule's effect."""
        return dict(self.rules[0][1])


def _specs() -> list[TaskSpec]:
    """All 34 success tests, in CALVIN's task order (docs/calvin.md, "The 34 tasks and their
    success tests")."""
    tests: dict[str, tuple[Callable[[Info, Info], bool], str]] = {}
    for c in S.BLOCKS:
        b = f"{c}_block"
        # docs/calvin.md, "The 34 tasks and their success tests": _right turns by -60 degrees, _left by +60
        tests[f"rotate_{b}_right"] = (rotate_object(b, -60), "rotate")
        tests[f"rotate_{b}_left"] = (rotate_object(b, 60), "rotate")
    for c in S.BLOCKS:
        b = f"{c}_block"
        tests[f"push_{b}_right"] = (push_object(b, 0.1), "push")
        tests[f"push_{b}_left"] = (push_object(b, -0.1), "push")
    tests["move_slider_left"] = (move_door_rel("base__slide", 0.15), "slider")
    tests["move_slider_right"] = (move_door_rel("base__slide", -0.15), "slider")
    tests["open_drawer"] = (move_door_rel("base__drawer", 0.12), "drawer")
    tests["close_drawer"] = (move_door_rel("base__drawer", -0.12), "drawer")
    for c in S.BLOCKS:
        b = f"{c}_block"
        tests[f"lift_{b}_table"] = (lift_object(b, 0.05, "base_link"), "lift")
        tests[f"lift_{b}_slider"] = (lift_object(b, 0.03, "plank_link"), "lift")
        tests[f"lift_{b}_drawer"] = (lift_object(b, 0.05, "drawer_link"), "lift")
    # The cabinet of the 34-task table has no roof, so the expert reaches over the door to
    # either side of it for place_in_slider (CALVIN's rule puts the block behind the door).
    tests["place_in_slider"] = (place_object("plank_link"), "place")
    tests["place_in_drawer"] = (place_object("drawer_link"), "place")
    tests["stack_block"] = (stack_objects, "stack")
    tests["unstack_block"] = (unstack_objects, "unstack")
    tests["turn_on_lightbulb"] = (toggle_light("lightbulb", 0, 1), "lightbulb")
    tests["turn_off_lightbulb"] = (toggle_light("lightbulb", 1, 0), "lightbulb")
    tests["turn_on_led"] = (toggle_light("led", 0, 1), "led")
    tests["turn_off_led"] = (toggle_light("led", 1, 0), "led")
    tests["push_into_drawer"] = (push_object_into(), "push_into_drawer")
    if set(tests) != set(R.TASKS):
        raise AssertionError(f"play-table tests and CALVIN's tasks differ: {set(tests) ^ set(R.TASKS)}")
    return [TaskSpec(name, *tests[name]) for name in R.TASKS]


TASK_SPECS: dict[str, TaskSpec] = {t.name: t for t in _specs()}
TASKS: tuple[str, ...] = tuple(TASK_SPECS)
# The foundation's 8 tasks, in their original order: the default (smoke) task set.
ARTICULATED_TASKS: tuple[str, ...] = ("open_drawer", "close_drawer", "move_slider_left", "move_slider_right",
                                      "turn_on_led", "turn_off_led", "turn_on_lightbulb", "turn_off_lightbulb")
TASK_SETS: dict[str, tuple[str, ...]] = {"articulated": ARTICULATED_TASKS, "all": TASKS}
TASK_CATEGORIES: dict[str, tuple[str, ...]] = {}
for _t in TASK_SPECS.values():
    TASK_CATEGORIES[_t.category] = TASK_CATEGORIES.get(_t.category, ()) + (_t.name,)


def task_set(name: str) -> tuple[str, ...]:
    """Task names of a named set ('articulated': the 8 foundation tasks, 'all': CALVIN's 34)."""
    if name not in TASK_SETS:
        raise ValueError(f"task_set must be one of {sorted(TASK_SETS)}, got {name!r}")
    return TASK_SETS[name]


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


def _quat_from_euler(e: np.ndarray) -> np.ndarray:
    """pybullet's getQuaternionFromEuler (extrinsic xyz) in numpy, (x, y, z, w)."""
    cr, cp, cy = np.cos(np.asarray(e) / 2)
    sr, sp, sy = np.sin(np.asarray(e) / 2)
    return np.array([sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
                     cr * cp * sy - sr * sp * cy, cr * cp * cy + sr * sp * sy])


def info_from_scene_obs(scene_obs: np.ndarray) -> Info:
    """Minimal info dict from a scene_obs: joints, lights and block poses, but no contacts or
    velocities, so only the articulated tasks can be judged on it (contact tests fail)."""
    so = np.asarray(scene_obs, dtype=np.float64)
    blocks = {b: {"pos": so[6 + 6 * k: 9 + 6 * k], "orn": _quat_from_euler(so[9 + 6 * k: 12 + 6 * k]),
                  "lin_vel": np.zeros(3), "ang_vel": np.zeros(3), "contacts": []}
              for k, b in enumerate(BLOCK_NAMES)}
    return {"scene_obs": so,
            "joints": {n: float(so[i]) for i, n in enumerate(S.SCENE_JOINTS)},
            "lights": {"lightbulb": {"logical_state": int(round(so[4]))},
                       "led": {"logical_state": int(round(so[5]))}},
            "blocks": blocks, "robot": {"contacts": []}}


