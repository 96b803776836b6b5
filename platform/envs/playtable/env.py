"""PlayTableEnv: a headless pybullet play table with CALVIN's observation and action layout."""

from __future__ import annotations

from typing import Any

import numpy as np
import pybullet as p

from platform.config.playtable import PlayTableConfig
from platform.envs.base import EnvAdapter
from platform.envs.playtable import scene as S
from platform.envs.playtable import states as ST

# CALVIN's neutral eval pose (docs/calvin.md, "robot_obs (15)"): arm joints and gripper; base at ROBOT_BASE_POS.
NEUTRAL_ROBOT_OBS = np.array(
    [0.02586889, -0.2313129, 0.5712808, 3.09045411, -0.02908596, 1.50013585, 0.07999963,
     -1.21779124, 1.03987629, 2.11978254, -2.34205014, -0.87015899, 1.64119093, 0.55344928, 1.0],
    dtype=np.float64,
)
NEUTRAL_JOINTS = NEUTRAL_ROBOT_OBS[7:14].copy()

ARM_JOINTS = tuple(range(7))
FINGER_JOINTS = (9, 10)
HAND_LINK = 8
TCP_LINK = 11
# CALVIN robot control: position control, max force 200, max velocity 2 (docs/calvin.md, "Robot").
ARM_FORCE = 200.0
ARM_MAX_VEL = 2.0
# Target-pose workspace clamp keeps a runaway target from dragging IK into odd solutions.
WORKSPACE_LOW = np.array([-0.65, -0.65, 0.27])
WORKSPACE_HIGH = np.array([0.55, 0.40, 0.95])
# Doors stay put when released: a velocity motor acting as joint friction (CALVIN: max force 4).
DOOR_FRICTION = {"base__drawer": 4.0, "base__slide": 4.0, "base__switch": 2.0}
BUTTON_SPRING_FORCE = 6.0


def _wrap(a: np.ndarray) -> np.ndarray:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


class PlayTableEnv(EnvAdapter):
    """CALVIN-like play table in its own pybullet DIRECT client.

    Actions: 7-d relative Cartesian in [-1, 1] (scaled by max_rel_pos / max_rel_orn and added to
    an internal target pose, as CALVIN's use_target_pose) with gripper -1 close / +1 open.
    """

    def __init__(self, cfg: PlayTableConfig | None = None) -> None:
        """Connect a DIRECT client and build the world."""
        self.cfg = cfg or PlayTableConfig()
        self.cid = p.connect(p.DIRECT)
        c = self.cid
        self.substeps = self.cfg.sim_freq // self.cfg.control_freq
        p.setTimeStep(1.0 / self.cfg.sim_freq, physicsClientId=c)
        p.setGravity(0, 0, -9.81, physicsClientId=c)
        p.setPhysicsEngineParameter(deterministicOverlappingPairs=1, physicsClientId=c)
        # ground: a plane for collisions, a thin box for (cheap) rendering
        self.ground = p.createMultiBody(
            0, p.createCollisionShape(p.GEOM_PLANE, physicsClientId=c),
            p.createVisualShape(p.GEOM_BOX, halfExtents=[2, 2, 0.001], rgbaColor=[0.6, 0.6, 0.6, 1],
                                physicsClientId=c), physicsClientId=c)
        self.all_tasks = self.cfg.task_set == "all"
        self.button_origin = np.array(S.button_origin(self.all_tasks))
        self.table = p.loadURDF(str(S.table_urdf_path(self.cfg.asset_dir, open_cabinet=self.all_tasks)),
                                useFixedBase=True,
                                physicsClientId=c)
        self.robot = p.loadURDF(str(S.panda_urdf_path(self.cfg.simple_visuals, self.cfg.asset_dir)),
                                basePosition=S.ROBOT_BASE_POS, useFixedBase=True,
                                flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=c)
        self.joint_idx: dict[str, int] = {}
        self.link_idx: dict[str, int] = {"base_link": -1}
        for j in range(p.getNumJoints(self.table, physicsClientId=c)):
            info = p.getJointInfo(self.table, j, physicsClientId=c)
            self.joint_idx[info[1].decode()] = j
            self.link_idx[info[12].decode()] = j
        h = self.cfg.block_size / 2
        self.blocks: dict[str, int] = {}
        for name in S.BLOCKS:
            col = p.createCollisionShape(p.GEOM_BOX, halfExtents=[h, h, h], physicsClientId=c)
            vis = p.createVisualShape(p.GEOM_BOX, halfExtents=[h, h, h], rgbaColor=S.BLOCK_COLORS[name],
                                      physicsClientId=c)
            uid = p.createMultiBody(self.cfg.block_mass, col, vis, basePosition=[0, 0, 1 + len(self.blocks)],
                                    physicsClientId=c)
            # CALVIN blocks: lateral friction 0.7
            p.changeDynamics(uid, -1, lateralFriction=0.7, physicsClientId=c)
            self.blocks[name] = uid
        self.body_names = {self.robot: "robot", self.table: "table", self.ground: "plane",
                           **{u: f"{n}_block" for n, u in self.blocks.items()}}
        self.robot_links = {-1: "base"}
        for j in range(p.getNumJoints(self.robot, physicsClientId=c)):
            self.robot_links[j] = p.getJointInfo(self.robot, j, physicsClientId=c)[12].decode()
        self.table_links = {v: k for k, v in self.link_idx.items()}
        for j in FINGER_JOINTS:
            p.changeDynamics(self.robot, j, lateralFriction=1.0, physicsClientId=c)
        # IK null space: limits and rest pose around CALVIN's neutral joints
        ll, ul = [], []
        for j in list(ARM_JOINTS) + list(FINGER_JOINTS):
            info = p.getJointInfo(self.robot, j, physicsClientId=c)
            ll.append(info[8])
            ul.append(info[9])
        self._ll, self._ul = ll, ul
        self._jr = [hi - lo for lo, hi in zip(ll, ul, strict=True)]
        self._rest = list(NEUTRAL_JOINTS) + [0.04, 0.04]
        self._static_view = p.computeViewMatrix([1.55, -1.75, 1.75], [-0.12, -0.05, 0.42], [0, 0, 1],
                                                physicsClientId=c)
        self._static_proj = p.computeProjectionMatrixFOV(self.cfg.static_fov * 2.0, 1.0, 0.01, 10.0,
                                                         physicsClientId=c)
        self._gripper_proj = p.computeProjectionMatrixFOV(self.cfg.gripper_fov, 1.0, 0.01, 2.0,
                                                          physicsClientId=c)
        self.target_pos = np.zeros(3)
        self.target_euler = np.zeros(3)
        self.gripper_action = 1.0
        self.led = 0
        self.bulb = 0
        self._button_was_down = False
        self._rng = np.random.default_rng()
        self._light_colors: dict[str, tuple] = {}
        self.reset(seed=0, render=False)

    # ------------------------------------------------------------------ state access
    def _joint(self, name: str) -> float:
        """Current position of a table joint."""
        return p.getJointState(self.table, self.joint_idx[name], physicsClientId=self.cid)[0]

    def tcp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """TCP position and quaternion (xyzw) in the world."""
        ls = p.getLinkState(self.robot, TCP_LINK, computeForwardKinematics=True, physicsClientId=self.cid)
        return np.array(ls[4]), np.array(ls[5])

    def link_pose(self, link: str) -> tuple[np.ndarray, np.ndarray]:
        """World pose of a table link by name (privileged state for experts)."""
        idx = self.link_idx[link]
        if idx < 0:
            pos, orn = p.getBasePositionAndOrientation(self.table, physicsClientId=self.cid)
            return np.array(pos), np.array(orn)
        ls = p.getLinkState(self.table, idx, computeForwardKinematics=True, physicsClientId=self.cid)
        return np.array(ls[4]), np.array(ls[5])

    def get_robot_obs(self) -> np.ndarray:
        """(15,) float32: tcp pos, tcp euler, gripper width, 7 joints, last gripper action."""
        pos, orn = self.tcp_pose()
        js = p.getJointStates(self.robot, list(ARM_JOINTS) + list(FINGER_JOINTS), physicsClientId=self.cid)
        q = [s[0] for s in js]
        eul = p.getEulerFromQuaternion(orn)
        return np.array([*pos, *eul, q[7] + q[8], *q[:7], self.gripper_action], dtype=np.float32)

    def get_scene_obs(self) -> np.ndarray:
        """(24,) float32: slide, drawer, button, switch, lightbulb, led, 3 x block pos+euler."""
        out = [self._joint(n) for n in S.SCENE_JOINTS] + [float(self.bulb), float(self.led)]
        for name in S.BLOCKS:
            pos, orn = p.getBasePositionAndOrientation(self.blocks[name], physicsClientId=self.cid)
            out += list(pos) + list(p.getEulerFromQuaternion(orn))
        return np.array(out, dtype=np.float32)

    def _contacts(self, body: int) -> list[tuple[str, str]]:
        """Sorted unique (body name, link name) pairs touching body."""
        pairs = set()
        for cp in p.getContactPoints(bodyA=body, physicsClientId=self.cid):
            other, link = cp[2], cp[4]
            oname = self.body_names.get(other, str(other))
            if other == self.table:
                lname = self.table_links.get(link, str(link))
            elif other == self.robot:
                lname = self.robot_links.get(link, str(link))
            else:
                lname = "base"
            pairs.add((oname, lname))
        return sorted(pairs)

    def get_info(self) -> dict:
        """Deep-copyable snapshot for task oracles (joints, lights, blocks, contacts, obs)."""
        c = self.cid
        pos, orn = self.tcp_pose()
        blocks = {}
        for name, uid in self.blocks.items():
            bp, bo = p.getBasePositionAndOrientation(uid, physicsClientId=c)
            lv, av = p.getBaseVelocity(uid, physicsClientId=c)
            blocks[f"{name}_block"] = {"pos": np.array(bp), "orn": np.array(bo), "lin_vel": np.array(lv),
                                       "ang_vel": np.array(av), "contacts": self._contacts(uid)}
        return {
            "robot_obs": self.get_robot_obs(),
            "scene_obs": self.get_scene_obs(),
            "joints": {n: self._joint(n) for n in S.SCENE_JOINTS},
            "lights": {"led": {"logical_state": int(self.led)}, "lightbulb": {"logical_state": int(self.bulb)}},
            "blocks": blocks,
            "robot": {"tcp_pos": pos, "tcp_orn": orn, "gripper_action": self.gripper_action,
                      "contacts": self._contacts(self.robot)},
            "target_pose": np.concatenate([self.target_pos, self.target_euler]),
        }

    # ------------------------------------------------------------------ rendering
    def render(self) -> dict[str, np.ndarray]:
        """Render both cameras with TinyRenderer (no shadows, no segmentation)."""
        c = self.cid
        flags = p.ER_NO_SEGMENTATION_MASK
        s = self.cfg.image_size_static
        img = p.getCameraImage(s, s, self._static_view, self._static_proj, shadow=0, flags=flags,
                               renderer=p.ER_TINY_RENDERER, physicsClientId=c)[2]
        static = np.asarray(img, dtype=np.uint8).reshape(s, s, 4)[:, :, :3]
        ls = p.getLinkState(self.robot, HAND_LINK, computeForwardKinematics=True, physicsClientId=c)
        hpos, horn = np.array(ls[4]), ls[5]
        rot = np.array(p.getMatrixFromQuaternion(horn)).reshape(3, 3)
        # camera on the back of the hand, looking along the fingers (hand +z) toward the tips
        eye = hpos + rot @ np.array([0.085, 0.0, 0.01])
        at = hpos + rot @ np.array([0.0, 0.0, 0.30])
        up = rot @ np.array([1.0, 0.0, 0.0])
        view = p.computeViewMatrix(eye.tolist(), at.tolist(), up.tolist(), physicsClientId=c)
        g = self.cfg.image_size_gripper
        img = p.getCameraImage(g, g, view, self._gripper_proj, shadow=0, flags=flags,
                               renderer=p.ER_TINY_RENDERER, physicsClientId=c)[2]
        gripper = np.asarray(img, dtype=np.uint8).reshape(g, g, 4)[:, :, :3]
        return {"rgb_static": static, "rgb_gripper": gripper}

    def get_obs(self, render: bool = True) -> dict:
        """Observation dict; images are zero arrays when render=False."""
        if render:
            obs = self.render()
        else:
            s, g = self.cfg.image_size_static, self.cfg.image_size_gripper
            obs = {"rgb_static": np.zeros((s, s, 3), np.uint8), "rgb_gripper": np.zeros((g, g, 3), np.uint8)}
        obs["robot_obs"] = self.get_robot_obs()
        obs["scene_obs"] = self.get_scene_obs()
        return obs

    # ------------------------------------------------------------------ lights
    def _update_lights(self) -> None:
        """Bulb on iff switch > midpoint (level); LED toggles on the button's rising edge."""
        lo, hi = S.JOINT_LIMITS["base__button"]
        down = self._joint("base__button") > (lo + hi) / 2
        if down and not self._button_was_down:
            self.led = 1 - self.led
        self._button_was_down = down
        lo, hi = S.JOINT_LIMITS["base__switch"]
        self.bulb = int(self._joint("base__switch") > (lo + hi) / 2)
        self._paint_lights()

    def _paint_lights(self) -> None:
        """Set the LED / bulb link colours from their logical state (only on change)."""
        for name, link, state in (("led", "led_link", self.led), ("lightbulb", "light_link", self.bulb)):
            rgba = S.LIGHT_ON[name] if state else S.LIGHT_OFF
            if self._light_colors.get(name) != rgba:
                p.changeVisualShape(self.table, self.link_idx[link], rgbaColor=rgba, physicsClientId=self.cid)
                self._light_colors[name] = rgba

    # ------------------------------------------------------------------ reset / step
    def _set_scene(self, scene_obs: np.ndarray) -> None:
        """Put joints, lights and blocks at a scene_obs."""
        c = self.cid
        so = np.asarray(scene_obs, dtype=np.float64)
        for i, name in enumerate(S.SCENE_JOINTS):
            lo, hi = S.JOINT_LIMITS[name]
            p.resetJointState(self.table, self.joint_idx[name], float(np.clip(so[i], lo, hi)), 0.0,
                              physicsClientId=c)
        for name, f in DOOR_FRICTION.items():
            p.setJointMotorControl2(self.table, self.joint_idx[name], p.VELOCITY_CONTROL, targetVelocity=0,
                                    force=f, physicsClientId=c)
        # button spring: a weak PD motor toward 0 so it pops back up after a press
        p.setJointMotorControl2(self.table, self.joint_idx["base__button"], p.POSITION_CONTROL,
                                targetPosition=0.0, force=BUTTON_SPRING_FORCE, positionGain=0.3,
                                velocityGain=1.0, physicsClientId=c)
        self.led = int(round(float(so[5])))
        self._button_was_down = self._joint("base__button") > 0.01
        for k, name in enumerate(S.BLOCKS):
            b = so[6 + 6 * k: 12 + 6 * k]
            p.resetBasePositionAndOrientation(self.blocks[name], b[:3].tolist(),
                                              p.getQuaternionFromEuler(b[3:6].tolist()), physicsClientId=c)
            p.resetBaseVelocity(self.blocks[name], [0, 0, 0], [0, 0, 0], physicsClientId=c)
        self._update_lights()

    def _set_robot(self, robot_obs: np.ndarray) -> None:
        """Put the arm at robot_obs' joints and reset the target pose to the resulting TCP."""
        c = self.cid
        ro = np.asarray(robot_obs, dtype=np.float64)
        q = ro[7:14]
        for j, v in zip(ARM_JOINTS, q, strict=False):
            p.resetJointState(self.robot, j, float(v), 0.0, physicsClientId=c)
        self.gripper_action = 1.0 if ro[14] > 0 else -1.0
        w = float(np.clip(ro[6] / 2, 0.0, 0.04))
        for j in FINGER_JOINTS:
            p.resetJointState(self.robot, j, w, 0.0, physicsClientId=c)
        self._apply_arm(q)
        self._apply_gripper()
        pos, orn = self.tcp_pose()
        self.target_pos = pos.copy()
        self.target_euler = np.array(p.getEulerFromQuaternion(orn))

    def reset(self, seed: int | None = None, state: dict[str, Any] | None = None, *,
              render: bool = True) -> dict:
        """Reset: seeded random scene with the robot at CALVIN's neutral pose, or an explicit state
        ({"robot_obs", "scene_obs"} or {"symbolic": {...}}); return the observation."""
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        rng = self._rng
        robot_obs = NEUTRAL_ROBOT_OBS
        if state is None:
            sym = ST.random_symbolic_state(rng, self.cfg.task_set)
            scene_obs = ST.scene_obs_from_symbolic(sym, rng, jitter=True)
        elif "symbolic" in state:
            scene_obs = ST.scene_obs_from_symbolic(state["symbolic"], rng)
            robot_obs = state.get("robot_obs", NEUTRAL_ROBOT_OBS)
        else:
            scene_obs = np.asarray(state["scene_obs"])
            robot_obs = np.asarray(state.get("robot_obs", NEUTRAL_ROBOT_OBS))
            if scene_obs.shape != (24,) or np.asarray(robot_obs).shape != (15,):
                raise ValueError(f"state shapes must be scene_obs (24,), robot_obs (15,); got "
                                 f"{scene_obs.shape}, {np.asarray(robot_obs).shape}")
        self._set_robot(robot_obs)
        self._set_scene(scene_obs)
        if self.all_tasks:
            # let blocks settle for one control step so that contact lists describe the reset
            # scene in the first start_info (block tasks test contacts)
            for _ in range(self.substeps):
                p.stepSimulation(physicsClientId=self.cid)
            self._update_lights()
        return self.get_obs(render)

    def refresh_contacts(self) -> None:
        """Recompute contact points without stepping (after teleporting bodies)."""
        p.performCollisionDetection(physicsClientId=self.cid)

    def _apply_arm(self, q: np.ndarray) -> None:
        """Position-control the arm toward joint targets q."""
        for j, v in zip(ARM_JOINTS, q, strict=False):
            p.setJointMotorControl2(self.robot, j, p.POSITION_CONTROL, targetPosition=float(v), force=ARM_FORCE,
                                    maxVelocity=ARM_MAX_VEL, physicsClientId=self.cid)

    def _apply_gripper(self) -> None:
        """Position-control both fingers: open 0.04 each, closed 0 (CALVIN: 0-0.04 per finger)."""
        target = 0.04 if self.gripper_action > 0 else 0.0
        force = 20.0 if self.gripper_action > 0 else 40.0
        for j in FINGER_JOINTS:
            p.setJointMotorControl2(self.robot, j, p.POSITION_CONTROL, targetPosition=target, force=force,
                                    maxVelocity=0.2, physicsClientId=self.cid)

    def validate_action(self, action: np.ndarray) -> np.ndarray:
        """Return action as a float64 (7,) array or raise ValueError (shape, finiteness, gripper)."""
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (7,):
            raise ValueError(f"action must have shape (7,), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action must be finite, got {a.tolist()}")
        # CALVIN asserts the gripper action is exactly -1 or 1
        if a[6] not in (-1.0, 1.0):
            raise ValueError(f"gripper action (action[6]) must be -1 (close) or +1 (open), got {a[6]!r}")
        return a

    def step(self, action: np.ndarray, *, render: bool = True) -> tuple[dict, dict]:
        """Apply one relative action for sim_freq // control_freq substeps; return obs, info."""
        a = self.validate_action(action)
        rel = np.clip(a[:6], -1.0, 1.0)
        self.target_pos = np.clip(self.target_pos + rel[:3] * self.cfg.max_rel_pos, WORKSPACE_LOW, WORKSPACE_HIGH)
        self.target_euler = _wrap(self.target_euler + rel[3:6] * self.cfg.max_rel_orn)
        self.gripper_action = float(a[6])
        quat = p.getQuaternionFromEuler(self.target_euler.tolist())
        q = p.calculateInverseKinematics(
            self.robot, TCP_LINK, self.target_pos.tolist(), quat, lowerLimits=self._ll, upperLimits=self._ul,
            jointRanges=self._jr, restPoses=self._rest, maxNumIterations=self.cfg.ik_iterations,
            residualThreshold=1e-4, physicsClientId=self.cid)
        self._apply_arm(np.asarray(q[:7]))
        self._apply_gripper()
        for _ in range(self.substeps):
            p.stepSimulation(physicsClientId=self.cid)
            self._update_lights()
        return self.get_obs(render), self.get_info()

    def close(self) -> None:
        """Disconnect this env's own client (safe to call twice)."""
        if self.cid is not None and self.cid >= 0:
            try:
                p.disconnect(physicsClientId=self.cid)
            except p.error:
                pass
            self.cid = -1

    def __del__(self) -> None:
        """Disconnect on garbage collection (only our own client id)."""
        try:
            self.close()
        except Exception:
            pass
