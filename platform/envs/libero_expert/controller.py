"""Waypoint control of the scripted LIBERO experts with the OSC_POSE controller.

Per pick-and-place (poses read from `sim.data` every step):
  above the grasp point -> down -> close -> lift -> above the target -> down -> open -> up.
The gripper keeps pointing down; only its yaw about z and its opening vary. Actions are in
LIBERO's convention (gripper +1 close), as stored in the official files.
"""

from __future__ import annotations

import numpy as np

from platform.envs.libero import LiberoEnv
from platform.envs.libero_expert.config import ExpertConfig
from platform.envs.libero_expert.grasp import FULL_OPEN, GraspPlanner

POS_SCALE = 0.05  # OSC_POSE output_max for position: action 1.0 = 5 cm per step (robosuite)
ROT_SCALE = 0.5  # OSC_POSE output_max for rotation: action 1.0 = 0.5 rad per step
OPEN, CLOSE = -1.0, 1.0  # LIBERO / robosuite gripper convention


def _quat_to_mat(q: np.ndarray) -> np.ndarray:
    """(4,) quaternion x, y, z, w -> (3, 3) rotation matrix."""
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _mat_to_axis_angle(r: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> (3,) axis-angle."""
    angle = np.arccos(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0))
    if angle < 1e-6:
        return np.zeros(3)
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    return axis / (2.0 * np.sin(angle)) * angle


class PickPlaceExpert(GraspPlanner):
    """Moves `obj` in/on `target`: a state machine over waypoints; `act()` gives the next
    LIBERO action (7,)."""

    def __init__(self, env: LiberoEnv, obj: str, target: str, cfg: ExpertConfig | None = None) -> None:
        self.env = env
        self.cfg = cfg or ExpertConfig()
        self.obj, self.target = obj, target
        self.reset()

    def reset(self) -> None:
        """Plan from the current scene (call after env.reset)."""
        self.quat0 = self.env.raw_obs["robot0_eef_quat"].copy()
        self.retries = 0
        self._samples = {}
        self._plan()

    def _plan(self) -> None:
        """Grasp point, gripper yaw and offsets from the object's current pose; phase 0."""
        sim = self.env.sim
        box_lo, box_hi = self._object_box(self.obj)
        self._obj_body = sim.model.body_name2id(self.env.inner.objects_dict[self.obj].root_body)
        self._heights = {}  # obstacle heightmap cache, this plan
        self._ignored = self._ignored_geoms()
        if "bowl" in self.obj:
            candidates = self._bowl_candidates(box_lo, box_hi)
        else:
            candidates = self._box_candidates(box_lo, box_hi)
        choice = self._choose(candidates)
        grasp, yaw, self.open_width = choice.point, choice.yaw, choice.width
        cz, sz = np.cos(yaw), np.sin(yaw)
        self.rot_target = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]]) @ _quat_to_mat(self.quat0)
        self.grasp_yaw = yaw
        self.obj_height = float(box_hi[2] - box_lo[2])
        self.grasp_below_top = float(box_hi[2] - grasp[2])
        self.grasp_above_bottom = float(grasp[2] - box_lo[2])
        # grasp point relative to the object's root body, so it follows the object if pushed
        self.grasp_offset = grasp - sim.data.body_xpos[self._obj_body]
        self.bottom_below_body = float(sim.data.body_xpos[self._obj_body][2] - box_lo[2])
        self.start_z = float(sim.data.body_xpos[self._obj_body][2])
        self.phase = 0
        self.phase_steps = 0
        self._trail: list[np.ndarray] = []  # eef positions in this phase

    # ---- control ----------------------------------------------------------------------------
    def _move(self, target: np.ndarray, grip: float) -> tuple[np.ndarray, float]:
        eef = self.env.raw_obs["robot0_eef_pos"]
        err = target - eef
        pos = np.clip(self.cfg.gain * err / POS_SCALE, -self.cfg.max_speed, self.cfg.max_speed)
        r_err = self.rot_target @ _quat_to_mat(self.env.raw_obs["robot0_eef_quat"]).T
        rot = np.clip(_mat_to_axis_angle(r_err) / ROT_SCALE, -1.0, 1.0)
        return np.concatenate([pos, rot, [grip]]), float(np.linalg.norm(err))

    def act(self) -> np.ndarray:
        """Next action; advances the phase when its waypoint is reached or its time is up."""
        c = self.cfg
        sim = self.env.sim
        grasp = sim.data.body_xpos[self._obj_body] + self.grasp_offset
        tgt = self._target_point()
        # the held object's bottom-centre over the target: offset by where it sits in the hand
        body = sim.data.body_xpos[self._obj_body]
        eef = self.env.raw_obs["robot0_eef_pos"]
        if self.phase >= 3:  # fixed when the gripper closed (live, it would chase itself)
            hand = self._hand
        elif self.phase == 2:
            hand = self._hand = eef - body + np.array([0, 0, self.bottom_below_body])
        else:
            hand = self.grasp_offset + np.array([0, 0, self.bottom_below_body])
        drop = tgt + hand + np.array([0, 0, c.place_clearance])
        if self.phase >= 3:  # once closed, waypoints start from where the object was grasped
            grasp = self._held_grasp
        carry_z = max(grasp[2] + c.lift, drop[2] + c.hover)
        approach = self._approach_grip()
        waypoints = [
            (grasp + [0, 0, c.hover], approach, False),
            (grasp, approach, False),
            (grasp, CLOSE, True),  # wait grip_steps
            (np.array([grasp[0], grasp[1], carry_z]), CLOSE, False),
            (np.array([drop[0], drop[1], carry_z]), CLOSE, False),
            (drop, CLOSE, False),
            (drop, OPEN, True),
            (drop + [0, 0, c.hover], OPEN, False),
        ]
        if self.phase >= len(waypoints):
            return self._move(waypoints[-1][0], OPEN)[0]
        target, grip, wait = waypoints[self.phase]
        action, err = self._move(target, grip)
        self.phase_steps += 1
        self._trail.append(self.env.raw_obs["robot0_eef_pos"].copy())
        # the OSC leaves a steady error of up to ~1 cm near the edge of the arm's workspace
        # (high above the cabinet of libero_spatial task 9): a waypoint the hand has stopped
        # short of counts as reached instead of waiting out the 120-step timeout
        w = c.stall_steps
        stalled = (len(self._trail) > w and err < c.stall_tol
                   and np.linalg.norm(self._trail[-1] - self._trail[-1 - w]) < 0.0015)
        done = (self.phase_steps >= c.grip_steps if wait
                else err < c.tol or stalled or self.phase_steps > 120)
        if done:
            if self.phase == 2:
                self._held_grasp = grasp.copy()
            if self.phase == 3 and sim.data.body_xpos[self._obj_body][2] < self.start_z + 0.03:
                if self.retries < self.cfg.max_retries:  # missed: plan again from the scene
                    self.retries += 1
                    self._plan()
                    return action
            self.phase += 1
            self.phase_steps = 0
            self._trail = []
        return action

    def _approach_grip(self) -> float:
        """Gripper command on the way down: open, or hold the fingers near `open_width`."""
        if self.open_width >= FULL_OPEN:
            return OPEN
        q = float(self.env.raw_obs["robot0_gripper_qpos"][0])
        if q < self.open_width - 0.002:
            return OPEN
        return CLOSE if q > self.open_width + 0.004 else 0.0

    @property
    def finished(self) -> bool:
        """All waypoints done."""
        return self.phase >= 8


class SequenceExpert:
    """The conjunction of in/on goals of a BDDL problem, solved one pick-and-place at a time."""

    def __init__(self, env: LiberoEnv, cfg: ExpertConfig | None = None) -> None:
        goal = env.inner.parsed_problem["goal_state"]
        bad = [g for g in goal if len(g) != 3 or g[0].lower() not in ("in", "on")]
        if not goal or bad:
            raise NotImplementedError(f"the scripted expert solves in/on goals only, got {goal}")
        self.env, self.cfg = env, cfg or ExpertConfig()
        self.goals = [(g[1], g[2]) for g in goal]
        self.index = 0
        self.current = PickPlaceExpert(env, *self.goals[0], self.cfg)

    def act(self) -> np.ndarray:
        """Next action; starts the next pick-and-place (planned from the scene) when one ends."""
        if self.current.finished and self.index + 1 < len(self.goals):
            self.index += 1
            self.current = PickPlaceExpert(self.env, *self.goals[self.index], self.cfg)
        return self.current.act()

    @property
    def finished(self) -> bool:
        """Every pick-and-place done."""
        return self.index + 1 == len(self.goals) and self.current.finished

    @property
    def phase_steps(self) -> int:
        """Steps spent in the current phase."""
        return self.current.phase_steps
