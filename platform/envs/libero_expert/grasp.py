"""Grasp planning against the LIBERO scene, from privileged object poses and geometry.

Bowls are grasped at the rim (fingers straddle the wall, radially), every other object at its
collision-box centre with the fingers closing along world y. The default grasp is kept unless
the gripper, lowered straight down, would hit something else; obstacle heights come from
downward `mj_ray` casts through the footprint of the gripper's collision geoms on a 2.5 mm
grid (see the package docstring for the alternatives and the tasks that need them).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from platform.envs.libero_expert.config import ExpertConfig

if TYPE_CHECKING:
    from platform.envs.libero import LiberoEnv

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


def _half_extent(m, d, g: int) -> np.ndarray:
    """Half extents of geom g's world AABB (boxes exactly, other types by bounding sphere)."""
    if m.geom_type[g] == 6:  # mjGEOM_BOX: rotate the half sizes into the world frame
        r = d.geom_xmat[g].reshape(3, 3)
        return np.abs(r) @ m.geom_size[g]
    return np.full(3, m.geom_rbound[g])


class GraspPlanner:
    """Grasp candidates, their clearance and the scene geometry behind them; the base class of
    PickPlaceExpert, whose `env`, `cfg`, `obj` and `target` it reads and whose per-plan caches
    (`_samples`, `_heights`, `_ignored`) it fills."""

    env: LiberoEnv
    cfg: ExpertConfig
    obj: str
    target: str
    grasp_clearance: float
    _samples: dict[float, np.ndarray]
    _heights: dict[tuple[int, int], float]
    _ignored: np.ndarray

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
