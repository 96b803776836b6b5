"""Scripted LIBERO demonstrations from privileged object poses with the OSC_POSE controller.

The official LIBERO datasets cannot be downloaded here, so this expert writes demonstrations
in their HDF5 layout (one file per task, `data/demo_<i>/obs/...`, see platform/data/libero.py).
It solves pick-and-place goals (`in <obj> <region>`, `on <obj> <target>`): LIBERO-Object
(every task) and LIBERO-Spatial (every task is "pick up the black bowl ... place it on the
plate"). Other goal kinds (open, turnon, ...) raise NotImplementedError.

The script, per episode (poses read from `sim.data` every step):
  above the grasp point -> down -> close -> lift -> above the target -> down -> open -> up.
The gripper keeps pointing down; only its yaw about z and its opening vary. Bowls are grasped
at the rim (fingers straddle the wall, radially), every other object at its collision-box
centre with the fingers closing along world y. The grasp is chosen against the scene: the
default (bowl wall at +y, unturned hand, fully open fingers) unless the gripper, lowered
straight down, would hit something else; obstacle heights come from downward `mj_ray` casts
through the footprint of the gripper's collision geoms (fingers, hand) on a 2.5 mm grid. Then
the cheapest clear alternative: for bowls another point of the rim (every 15 degrees, the hand
turned to keep the fingers radial) and, where even that leaves no room, part-open fingers
(the bowl in the open drawer of libero_spatial task 4, whose walls stand above the bowl's
rim); for boxes the hand shifted along the side the fingers do not close on (the cream cheese
of libero_object task 1, whose tall neighbours the palm would hit). A grasp that does not
lift the object is retried from a fresh plan (ExpertConfig.max_retries). A waypoint the hand
has stopped short of (the OSC's steady error near the workspace edge) counts as reached.
Actions are in LIBERO's convention (gripper +1 close), as stored in the official files; the
gripper command is 0 (hold) while part-open fingers are held at their opening.

Measured 2026-12-14 (--no-render, init states 0..N-1): every LIBERO-Object and LIBERO-Spatial
task 10/10 (N = 10); libero_spatial tasks 4 and 9 and libero_object task 1 (the three that
failed before) 50/50 (N = 50); libero_10 task 0 and libero_90 tasks 9 and 50 5/5 (N = 5).
Episodes are deterministic only given the process's history: the pre-init random placement
of a reset changes the solver's warm start, so a rerun in another order can differ.

CLI: `python -m platform.envs.libero_expert --suite libero_object --out data/libero/scripted
      [--tasks 0 1] [--episodes 50] [--no-render] [--image-size 128] [--fast-render]`; prints the
success rate per task.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from platform.envs.libero import LiberoEnv, LiberoEnvConfig, quat_to_axis_angle, robot_obs_from_raw

POS_SCALE = 0.05  # OSC_POSE output_max for position: action 1.0 = 5 cm per step (robosuite)
ROT_SCALE = 0.5  # OSC_POSE output_max for rotation: action 1.0 = 0.5 rad per step
OPEN, CLOSE = -1.0, 1.0  # LIBERO / robosuite gripper convention
# the open Panda gripper's collision geoms as boxes in the eef frame at yaw 0, measured in sim
# (mesh AABBs): (a_lo, a_hi) along the finger axis (world y), (b_lo, b_hi) across (world x),
# z_lo the lowest point above the eef (m); the two fingers, then the hand
GRIPPER_PARTS = ((0.039, 0.065, -0.011, 0.013, -0.01), (-0.065, -0.039, -0.011, 0.013, -0.01),
                 (-0.1, 0.104, -0.026, 0.037, 0.03))
FULL_OPEN = 0.04  # finger joint position (m) of the fully open gripper


@dataclass
class Grasp:
    """A grasp candidate: eef point (3,), yaw about z from the reset orientation (rad), finger
    opening (finger joint position, m) on the way down, and a cost (lower is preferred)."""

    point: np.ndarray
    yaw: float
    width: float
    cost: float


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


@dataclass
class ExpertConfig:
    """Gains, clearances and timing of the scripted pick-and-place."""

    max_speed: float = 0.6  # cap on |position action| per axis (0.6 = 3 cm per step)
    gain: float = 1.0  # position action = gain * error / POS_SCALE
    hover: float = 0.10  # m above the grasp/target point for the approach
    lift: float = 0.18  # m above the grasp point after grasping
    place_clearance: float = 0.03  # m between the held object's bottom and the target's top
    tol: float = 0.008  # m: a waypoint is reached when the error is below this
    grip_steps: int = 12  # steps holding the gripper command before moving on
    max_steps: int = 400
    stall_steps: int = 10  # a waypoint also counts as reached when the error is below
    stall_tol: float = 0.025  # stall_tol (m) and the hand moved < 1.5 mm in stall_steps steps
    rim_inset: float = 0.004  # m: bowl grasp point inside the outer rim radius
    max_retries: int = 2  # new grasp attempts when the object did not come up with the hand
    # grasp choice: the default grasp (unturned hand; bowl wall at +y) unless the open gripper,
    # lowered straight down, would come within `clearance` (m, vertically) of another object,
    # sampled `clearance_xy` (m) beyond the gripper's footprint; then the cheapest clear one
    clearance: float = 0.006
    clearance_xy: float = 0.004
    # also try the hand turned onto a side of the object that fits between the fingers (only
    # when the default grasp is blocked); off by default: no measured task needs it (the
    # shifted unturned hand solves the cream cheese) and it is not measured since the grasp
    # is chosen by clearance (before that it failed libero_10 task 0)
    align_yaw: bool = False
    # finger joint position (m) of the part-open gripper tried for bowls whose surroundings
    # leave no room for fully open fingers (the bowl in the drawer of libero_spatial task 4);
    # the gripper command is then 0 (hold) once the fingers are there
    narrow_open: float = 0.026


class PickPlaceExpert:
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
        self._samples: dict[float, np.ndarray] = {}
        self._plan()

    def _plan(self) -> None:
        """Grasp point, gripper yaw and offsets from the object's current pose; phase 0."""
        sim = self.env.sim
        box_lo, box_hi = self._object_box(self.obj)
        self._obj_body = sim.model.body_name2id(self.env.inner.objects_dict[self.obj].root_body)
        self._heights: dict[tuple[int, int], float] = {}  # obstacle heightmap cache, this plan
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

    # ---- grasp choice -----------------------------------------------------------------------
    def _bowl_candidates(self, lo: np.ndarray, hi: np.ndarray) -> list[Grasp]:
        """Rim grasps around the bowl, fingers radial across the wall; the first (wall at +y,
        fingers along world y, gripper fully open) is the default."""
        centre = (lo + hi) / 2
        radius = (hi[1] - lo[1]) / 2
        out = []
        for k in range(24):  # every 15 degrees, starting at +y
            phi = np.pi / 2 + k * np.pi / 12
            turn = abs(np.angle(np.exp(1j * (phi - np.pi / 2))))
            yaw = float(phi % np.pi - np.pi / 2)  # finger axis (-sin, cos) = +-(cos, sin)(phi)
            # the default, then part-open fingers all around: with fully open ones a bowl
            # grasped on a turned hand (libero_spatial task 4) could stay hooked on the inner
            # finger after the release (1 of 30 perturbed runs)
            options = [(self.cfg.rim_inset, FULL_OPEN, 0.0)] if k == 0 else []
            options.append((self.cfg.rim_inset + 0.006, self.cfg.narrow_open, 0.05))
            for inset, width, extra in options:
                r = radius - inset
                point = np.array([centre[0] + r * np.cos(phi), centre[1] + r * np.sin(phi),
                                  hi[2] - 0.015])
                out.append(Grasp(point, yaw, width, abs(yaw) + 0.2 * turn + extra))
        return out

    def _box_candidates(self, lo: np.ndarray, hi: np.ndarray) -> list[Grasp]:
        """Grasps at the collision-box centre with the unturned hand (the default), shifted along
        the side the fingers do not close on and, with `align_yaw`, turned onto a side that
        fits between the fingers."""
        centre = (lo + hi) / 2
        base = np.array([centre[0], centre[1], max(centre[2], lo[2] + 0.02)])
        yaws = [0.0]
        if self.cfg.align_yaw:
            yaws += [y for y in self._fitting_yaws(self.obj) if abs(y) > 1e-3]
        out = []
        for yaw in yaws:
            across = np.array([np.cos(yaw), np.sin(yaw), 0.0])  # the hand's non-finger axis
            half = self._extent(self.obj, across[:2]) / 2
            for s in (0.0, -0.01, 0.01, -0.02, 0.02, -0.03, 0.03, -0.04, 0.04):
                if s == 0.0 or abs(s) <= half - 0.008:  # the fingers stay on the object
                    out.append(Grasp(base + s * across, yaw, FULL_OPEN, abs(s) + 0.5 * abs(yaw)))
        return out

    def _choose(self, candidates: list[Grasp]) -> Grasp:
        """The default (first) candidate if the open gripper comes down clear of other objects,
        else the cheapest clear one, else the one with the most clearance."""
        best, best_gap = candidates[0], -np.inf
        for g in [candidates[0]] + sorted(candidates[1:], key=lambda g: g.cost):
            gap = self._gripper_clearance(g.point, g.yaw, g.width)
            if gap >= self.cfg.clearance:
                best, best_gap = g, gap
                break
            if gap > best_gap:
                best, best_gap = g, gap
        self.grasp_clearance = float(best_gap)
        return best

    def _gripper_clearance(self, point: np.ndarray, yaw: float, width: float = FULL_OPEN) -> float:
        """Smallest vertical gap (m) between the gripper (fingers opened to `width`, hand)
        lowered straight down to eef = `point` with yaw `yaw` and any collision surface below
        it other than the robot's and the object's."""
        if width not in self._samples:  # footprint grid (a, b, z_lo) of every part
            m, step, rows = self.cfg.clearance_xy, 0.0025, []
            for i, (a_lo, a_hi, b_lo, b_hi, z_lo) in enumerate(GRIPPER_PARTS):
                if i < 2:  # a finger: its inner face at +-(width - 0.001)
                    shift = np.sign(a_lo) * (width - FULL_OPEN)
                    a_lo, a_hi = a_lo + shift, a_hi + shift
                a = np.linspace(a_lo - m, a_hi + m, int((a_hi - a_lo + 2 * m) / step) + 2)
                b = np.linspace(b_lo - m, b_hi + m, int((b_hi - b_lo + 2 * m) / step) + 2)
                aa, bb = np.meshgrid(a, b)
                rows.append(np.stack([aa.ravel(), bb.ravel(), np.full(aa.size, z_lo)], axis=1))
            self._samples[width] = np.concatenate(rows)
        a, b, z_lo = self._samples[width].T
        c, s = np.cos(yaw), np.sin(yaw)
        # finger axis (-sin, cos): world y at yaw 0; the other hand axis (cos, sin)
        xy = point[:2] + np.stack([-s * a + c * b, c * a + s * b], axis=1)
        return float(np.min(point[2] + z_lo - self._surface_heights(xy)))

    def _surface_heights(self, xy: np.ndarray) -> np.ndarray:
        """(N,) top of the highest collision surface at each of `xy` (N, 2), ignoring the robot
        and the object to grasp: downward rays on a 2.5 mm grid, cached for this plan."""
        import mujoco

        keys = np.round(xy / 0.0025).astype(np.int64)
        m, d = self.env.sim.model._model, self.env.sim.data._data
        ignore = self._ignored
        geom = np.array([-1], dtype=np.int32)  # mj_ray writes the hit geom here
        out = np.empty(len(keys))
        for i, (kx, ky) in enumerate(keys.tolist()):
            h = self._heights.get((kx, ky))
            if h is None:
                z, h = 3.0, -np.inf
                for _ in range(60):  # re-cast below every ignored hit
                    dist = mujoco.mj_ray(m, d, np.array([kx * 0.0025, ky * 0.0025, z]),
                                         np.array([0.0, 0.0, -1.0]), None, 1, -1, geom)
                    if geom[0] < 0:
                        break
                    z -= dist
                    if not ignore[geom[0]]:
                        h = z
                        break
                    z -= 1e-4
                self._heights[(kx, ky)] = h
            out[i] = h
        return out

    def _ignored_geoms(self) -> np.ndarray:
        """(ngeom,) bool: visual geoms and the collision geoms of the robot and of the object
        to grasp, which the obstacle rays pass through."""
        m = self.env.sim.model._model
        robot = [b for b in range(m.nbody)
                 if (self.env.sim.model.body_id2name(b) or "").startswith(("robot0", "gripper0"))]
        root, _ = self._collision_geoms(self.obj)
        sub = {root}
        for b in range(m.nbody):
            if m.body_parentid[b] in sub:
                sub.add(b)
        bodies = np.zeros(m.nbody, dtype=bool)
        bodies[list(sub) + robot] = True
        visual = (m.geom_contype == 0) & (m.geom_conaffinity == 0)
        return visual | bodies[m.geom_bodyid]

    def _fitting_yaws(self, name: str) -> list[float]:
        """Yaws (|yaw| <= pi/2) that put the finger axis (world y at the reset pose) along an
        object axis whose extent fits between the open fingers; [] for objects on their side."""
        d = self.env.sim.data._data
        root, _ = self._collision_geoms(name)
        axes = d.xmat[root].reshape(3, 3)
        out = []
        for k in (0, 1):
            u = axes[:2, k].copy()
            if np.linalg.norm(u) < 1e-6:
                return []
            u /= np.linalg.norm(u)
            if self._extent(name, u) < 0.07:
                yaw = np.arctan2(u[1], u[0]) - np.pi / 2
                out.append(float((yaw + np.pi / 2) % np.pi - np.pi / 2))
        return out

    def _extent(self, name: str, u: np.ndarray) -> float:
        """Width (m) of an object's collision geoms along the horizontal unit vector `u`."""
        sim = self.env.sim
        m, d = sim.model._model, sim.data._data
        _, geoms = self._collision_geoms(name)
        u3 = np.array([u[0], u[1], 0.0]) / np.linalg.norm(u)
        proj = []
        for g in geoms:
            c = float(u3 @ d.geom_xpos[g])
            if m.geom_type[g] == 6:
                h = float(np.abs(u3 @ d.geom_xmat[g].reshape(3, 3)) @ m.geom_size[g])
            else:
                h = float(m.geom_rbound[g])
            proj += [c - h, c + h]
        return (max(proj) - min(proj)) if proj else 0.0

    # ---- privileged geometry ----------------------------------------------------------------
    def _object_box(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """World AABB (lo, hi) of an object's collision geoms (bounding spheres per geom)."""
        sim = self.env.sim
        m, d = sim.model._model, sim.data._data
        root, geoms = self._collision_geoms(name)
        if not geoms:
            p = d.xpos[root]
            return p - 0.02, p + 0.02
        lo = np.min([d.geom_xpos[g] - _half_extent(m, d, g) for g in geoms], axis=0)
        hi = np.max([d.geom_xpos[g] + _half_extent(m, d, g) for g in geoms], axis=0)
        return lo, hi

    def _collision_geoms(self, name: str) -> tuple[int, list[int]]:
        """(root body id, collision geom ids of the object's body subtree)."""
        sim = self.env.sim
        m = sim.model._model
        obj = self.env.inner.objects_dict.get(name) or self.env.inner.fixtures_dict.get(name)
        root = sim.model.body_name2id(obj.root_body)
        bodies = {root}
        for b in range(m.nbody):  # the object's subtree (bodies are ordered parent first)
            if m.body_parentid[b] in bodies:
                bodies.add(b)
        geoms = [g for g in range(m.ngeom)
                 if m.geom_bodyid[g] in bodies and (m.geom_contype[g] or m.geom_conaffinity[g])]
        return root, geoms

    def _target_point(self) -> np.ndarray:
        """Where the held object's bottom-centre goes: the region site or the target's top."""
        sim = self.env.sim
        names = [sim.model.site_id2name(i) for i in range(sim.model.nsite)]
        if self.target in names:
            site = sim.data.site_xpos[sim.model.site_name2id(self.target)].copy()
            if self.target.endswith("_contain_region"):  # into a container: from above its rim
                owner = self.target[: -len("_contain_region")]
                if owner in self.env.inner.objects_dict or owner in self.env.inner.fixtures_dict:
                    _, hi = self._object_box(owner)
                    site[2] = hi[2]
            return site
        lo, hi = self._object_box(self.target)
        return np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, hi[2]])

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


def _half_extent(m, d, g: int) -> np.ndarray:
    """Half extents of geom g's world AABB (boxes exactly, other types by bounding sphere)."""
    if m.geom_type[g] == 6:  # mjGEOM_BOX: rotate the half sizes into the world frame
        r = d.geom_xmat[g].reshape(3, 3)
        return np.abs(r) @ m.geom_size[g]
    return np.full(3, m.geom_rbound[g])


def run_episode(env: LiberoEnv, init_index: int, expert_cfg: ExpertConfig | None = None,
                record: bool = False, extra_steps: int = 10) -> dict:
    """One scripted episode from the task's init state `init_index`.

    Returns {"success", "steps", "init_index"} and, with `record`, the per-step arrays of the
    official layout (obs before each action, the action, states, rewards, dones).
    """
    env.reset(state={"init_index": init_index})
    expert = SequenceExpert(env, expert_cfg)
    cfg = expert.cfg
    rec: dict[str, list] = {k: [] for k in ("agentview_rgb", "eye_in_hand_rgb", "gripper_states",
                                            "joint_states", "ee_states", "actions", "states",
                                            "robot_states", "rewards", "dones")}
    steps, after, ok = 0, 0, False
    while steps < cfg.max_steps * len(expert.goals) and after < extra_steps:
        raw = env.raw_obs
        action = expert.act()
        if record:
            if env.cfg.render:
                rec["agentview_rgb"].append(raw["agentview_image"])  # raw: upside down, as LIBERO
                rec["eye_in_hand_rgb"].append(raw["robot0_eye_in_hand_image"])
            rec["gripper_states"].append(raw["robot0_gripper_qpos"])
            rec["joint_states"].append(raw["robot0_joint_pos"])
            rec["ee_states"].append(np.concatenate(
                [raw["robot0_eef_pos"], quat_to_axis_angle(raw["robot0_eef_quat"])]))
            rec["robot_states"].append(np.concatenate(
                [raw["robot0_gripper_qpos"], raw["robot0_eef_pos"], raw["robot0_eef_quat"]]))
            rec["states"].append(env.env.get_sim_state())
            rec["actions"].append(action)
        env.step_raw(action)
        steps += 1
        ok = env.check_success()
        if record:
            rec["rewards"].append(float(ok))
            rec["dones"].append(int(ok))
        if expert.finished:  # a few steps past the last waypoint, then judge the final state
            after += 1
    success = bool(ok) if steps else False
    out = {"success": success, "steps": steps, "init_index": init_index}
    if record:
        out["arrays"] = {k: np.asarray(v) for k, v in rec.items() if v}
    return out


def write_task_file(path: Path, env: LiberoEnv, demos: list[dict]) -> None:
    """Write successful recorded episodes as one official-layout LIBERO HDF5 file, atomically."""
    import os
    import tempfile

    import h5py

    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        with h5py.File(tmp, "w") as f:
            data = f.create_group("data")
            problem = {"problem_name": env.inner.parsed_problem["problem_name"],
                       "domain_name": env.env.domain_name, "language_instruction": env.language}
            data.attrs["problem_info"] = json.dumps(problem)
            data.attrs["env_args"] = json.dumps({
                "type": 1, "env_name": problem["problem_name"],
                "env_kwargs": {k: v for k, v in env.env_args.items() if k != "bddl_file_name"},
            })
            data.attrs["bddl_file_name"] = env.bddl_file
            data.attrs["bddl_file_content"] = Path(env.bddl_file).read_text()
            data.attrs["macros_image_convention"] = "opengl"  # images stored upside down
            data.attrs["scripted_expert"] = "platform.envs.libero_expert"
            total = 0
            for i, demo in enumerate(demos):
                a = demo["arrays"]
                g = data.create_group(f"demo_{i}")
                obs = g.create_group("obs")
                for key in ("agentview_rgb", "eye_in_hand_rgb"):
                    if key in a:
                        obs.create_dataset(key, data=a[key].astype(np.uint8), compression="gzip",
                                           compression_opts=4)
                obs.create_dataset("gripper_states", data=a["gripper_states"])
                obs.create_dataset("joint_states", data=a["joint_states"])
                obs.create_dataset("ee_states", data=a["ee_states"])
                obs.create_dataset("ee_pos", data=a["ee_states"][:, :3])
                obs.create_dataset("ee_ori", data=a["ee_states"][:, 3:])
                for key in ("actions", "states", "robot_states", "rewards", "dones"):
                    g.create_dataset(key, data=a[key])
                g.attrs["num_samples"] = len(a["actions"])
                g.attrs["init_index"] = demo["init_index"]
                g.attrs["init_state"] = env.init_states[demo["init_index"]]
                total += len(a["actions"])
            data.attrs["num_demos"] = len(demos)
            data.attrs["total"] = total
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def generate(suite: str, task_ids: list[int] | None, episodes: int, out: Path | None,
             render: bool, expert_cfg: ExpertConfig | None = None,
             env_cfg: LiberoEnvConfig | None = None) -> dict:
    """Run `episodes` scripted episodes per task (init states 0..episodes-1); write files if
    `out`. Returns {task_name: {"success_rate", "episodes", "mean_steps", "wall_s"}}."""
    from platform.envs.libero import canonical_suite, task_names

    suite = canonical_suite(suite)
    names = task_names(suite)
    ids = task_ids if task_ids is not None else list(range(len(names)))
    env_cfg = env_cfg or LiberoEnvConfig(render=render)
    report: dict = {}
    for tid in ids:
        t0 = time.time()
        env = LiberoEnv(suite, tid, env_cfg)
        try:
            results = [run_episode(env, i % env.num_init_states, expert_cfg, record=out is not None)
                       for i in range(episodes)]
            ok = [r for r in results if r["success"]]
            if out is not None and ok:
                write_task_file(Path(out) / suite / f"{env.task_name}_demo.hdf5", env, ok)
        finally:
            env.close()
        report[env.task_name] = {
            "success_rate": len(ok) / max(1, len(results)), "episodes": len(results),
            "mean_steps": float(np.mean([r["steps"] for r in results])) if results else 0.0,
            "wall_s": time.time() - t0,
        }
        print(f"[expert] {suite} task {tid} {env.task_name}: "
              f"{len(ok)}/{len(results)} ({report[env.task_name]['mean_steps']:.0f} steps avg, "
              f"{time.time() - t0:.0f}s)", flush=True)
    return report


def main(argv: list[str] | None = None) -> int:
    """CLI entry point."""
    parser = argparse.ArgumentParser(prog="python -m platform.envs.libero_expert", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suite", required=True)
    parser.add_argument("--out", default=None, help="root folder for <suite>/<task>_demo.hdf5")
    parser.add_argument("--tasks", type=int, nargs="*", default=None)
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--no-render", action="store_true", help="state only (no images stored)")
    parser.add_argument("--report", default=None, help="write the per-task success JSON here")
    parser.add_argument("--image-size", type=int, default=LiberoEnvConfig.image_size,
                        help="camera size in px (LIBERO's datasets: 128; smaller renders faster)")
    parser.add_argument("--fast-render", action="store_true", help="LiberoEnvConfig.fast_render")
    args = parser.parse_args(argv)
    env_cfg = LiberoEnvConfig(render=not args.no_render, image_size=args.image_size,
                              fast_render=args.fast_render)
    report = generate(args.suite, args.tasks, args.episodes,
                      Path(args.out) if args.out else None, render=not args.no_render, env_cfg=env_cfg)
    rates = [r["success_rate"] for r in report.values()]
    print(f"[expert] mean success {np.mean(rates):.3f} over {len(rates)} tasks", flush=True)
    if args.report:
        from platform.files import atomic_write_text

        atomic_write_text(Path(args.report), json.dumps(report, indent=1))
    return 0


# robot_obs_from_raw is re-exported for writers that build the platform layout from raw obs
__all__ = ["ExpertConfig", "PickPlaceExpert", "SequenceExpert", "run_episode", "write_task_file", "generate",
           "robot_obs_from_raw"]

if __name__ == "__main__":
    sys.exit(main())
