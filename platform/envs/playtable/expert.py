"""Scripted expert for the play-table tasks: waypoints + a P-controller on the env's internal
target pose, using privileged link and block poses from pybullet.

The articulated tasks (drawer, slider, button, switch) push or pull with closed fingers; the
block tasks (block_plans.py) grasp top-down with the hand yaw-aligned to the block."""

from __future__ import annotations

import numpy as np

from platform.envs.playtable import block_plans as BP
from platform.envs.playtable import scene as S
from platform.envs.playtable.block_plans import Waypoint
from platform.envs.playtable.env import PlayTableEnv, _wrap
from platform.envs.playtable.tasks import ARTICULATED_TASKS, BLOCK_NAMES

# Canonical top-down TCP orientation: roll pi, yaw pi/2 puts the finger axis along world x,
# so the hand's narrow side faces the drawer handle and the cabinet (CALVIN's neutral yaw ~1.5).
CANON_EULER = np.array([np.pi, 0.0, np.pi / 2])
Z_SAFE = 0.60
FINGER_TIP_BELOW_TCP = 0.005
MAX_STEPS = 140
CABINET_INSIDE_Y = 0.10  # behind the sliding door's plane (SLIDE_ORIGIN y 0.105)
CABINET_EXIT_Y = -0.02
FRONT_Y = -0.25  # in front of the desk edge: over the open drawer
NEUTRAL_TCP_XY = (0.024, -0.232)  # the TCP of CALVIN's neutral joint pose (env.NEUTRAL_JOINTS)
FRONT_TASKS = ("open_drawer", "close_drawer", "lift_red_block_drawer", "lift_blue_block_drawer",
               "lift_pink_block_drawer", "place_in_drawer")  # they work over the drawer
HAND_HALF = (0.10, 0.025)  # the hand's half length along the finger axis and half thickness
HAND_BOTTOM_ABOVE_TCP = 0.05  # the hand body's underside above the TCP (fingers below it)


class ScriptedExpert:
    """Emits 7-d relative actions that solve one of the 34 play-table tasks."""

    def __init__(self, env: PlayTableEnv) -> None:
        """Bind to an env (its pybullet state is read directly)."""
        self.env = env
        self._max_steps = MAX_STEPS
        self.task: str | None = None
        self._wps: list[Waypoint] = []
        self._i = 0
        self._n = 0
        self._steps = 0
        self._speed = 1.0
        self._last_tcp: np.ndarray | None = None
        self._stall = 0

    @property
    def done(self) -> bool:
        """True once the last waypoint is reached or the step budget is spent."""
        return self._i >= len(self._wps) or self._steps >= self._max_steps

    def reset(self, task: str, rng: np.random.Generator | None = None) -> None:
        """Plan waypoints for task from the current privileged state."""
        rng = rng if rng is not None else np.random.default_rng()
        self.task = task
        self._speed = float(rng.uniform(0.75, 1.0))
        tcp, _ = self.env.tcp_pose()
        wps: list[Waypoint] = []
        z_safe = Z_SAFE + float(rng.uniform(-0.02, 0.02))
        block = task not in ARTICULATED_TASKS
        self._max_steps = BP.MAX_STEPS.get(task, BP.DEFAULT_MAX_STEPS) if block else MAX_STEPS
        holding = block and BP.held_block(self.env) is not None
        grip = self.env.gripper_action if holding else -1.0
        if tcp[1] > CABINET_INSIDE_Y and not holding:
            # an empty hand left inside the cabinet (after place_in_slider) rises over the door
            # and comes out before it goes anywhere; a straight line would hit the door
            yaw = BP._current_yaw(self.env)
            wps += [Waypoint(np.array([tcp[0], tcp[1], BP.Z_CABINET]), tol=0.02, yaw=yaw),
                    Waypoint(np.array([tcp[0], CABINET_EXIT_Y, BP.Z_CABINET]), tol=0.02, yaw=yaw)]
        elif tcp[2] < z_safe - 0.03:
            wps.append(Waypoint(np.array([tcp[0], tcp[1], z_safe]), tol=0.02, gripper=grip))
        if tcp[1] < FRONT_Y and self.env.all_tasks and task not in FRONT_TASKS:
            # after a task over the open drawer the arm is folded; from there the IK can stall
            # short of the cabinet (official chain 161) or turn the wrist too little to rotate a
            # block (chains 419, 901). Passing over the neutral pose's TCP unfolds it (the IK's
            # rest pose is the neutral pose). The 8-task table keeps its old paths.
            wps.append(Waypoint(np.array([*NEUTRAL_TCP_XY, max(z_safe, tcp[2])]), tol=0.03, gripper=grip))
        if block:
            wps += BP.plan(self.env, task, rng, z_safe)
        else:
            wps += getattr(self, f"_plan_{task}")(rng, z_safe)
        self._wps, self._i, self._n, self._steps, self._stall = wps, 0, 0, 0, 0
        self._last_tcp = None

    # ------------------------------------------------------------------ plans
    def _descend(self, above: np.ndarray, at: np.ndarray, z_safe: float) -> list[Waypoint]:
        """Travel at safe height over `above`, then descend to `at` (gripper closed)."""
        return [Waypoint(np.array([above[0], above[1], z_safe]), tol=0.02),
                Waypoint(above, tol=0.015), Waypoint(at, tol=0.006)]

    def _drawer_handle(self) -> np.ndarray:
        """World position of the drawer handle bar centre."""
        pos, _ = self.env.link_pose("drawer_link")
        return pos + np.array(S.DRAWER_HANDLE_OFFSET)


    def _plan_open_drawer(self, rng: np.random.Generator, z_safe: float) -> list[Waypoint]:
        """Hook the closed fingers between handle and front panel, pull to the limit, lift out."""
        h = self._drawer_handle()
        q = self.env._joint("base__drawer")
        g = np.array([h[0] + rng.uniform(-0.035, 0.035), h[1] + 0.035, h[2] - 0.012 + rng.uniform(-0.004, 0.004)])
        above = g + np.array([0, 0, 0.15])
        pull = g + np.array([0, -(S.JOINT_LIMITS["base__drawer"][1] - q) - 0.03, 0])
        return self._descend(above, g, z_safe) + [
            Waypoint(pull, tol=0.01, stall_ok=True),
            Waypoint(pull + np.array([0, 0.0, 0.14]), tol=0.02)]

    def _plan_close_drawer(self, rng: np.random.Generator, z_safe: float) -> list[Waypoint]:
        """Stand in front of the handle, push the drawer shut, back off."""
        h = self._drawer_handle()
        q = self.env._joint("base__drawer")
        f = np.array([h[0] + rng.uniform(-0.035, 0.035), h[1] - 0.04, h[2] - 0.008 + rng.uniform(-0.004, 0.004)])
        push = f + np.array([0, q + 0.025, 0])
        return self._descend(f + np.array([0, 0, 0.12]), f, z_safe) + [
            Waypoint(push, tol=0.01, stall_ok=True),
            Waypoint(push + np.array([0, -0.05, 0.10]), tol=0.02)]

    def _plan_slider(self, rng: np.random.Generator, z_safe: float, left: bool) -> list[Waypoint]:
        """Drop beside the door handle and push it sideways to the end stop."""
        h = BP.slide_handle(self.env)
        q = self.env._joint("base__slide")
        side = 1.0 if left else -1.0  # push from the right side to move left (-x)
        s = np.array([h[0] + side * 0.04, h[1] + rng.uniform(-0.004, 0.004), h[2] + 0.024 + rng.uniform(-0.005, 0.005)])  # hand clears the bar top
        travel = (S.JOINT_LIMITS["base__slide"][1] - q) if left else q
        end = s + np.array([-side * (travel + 0.03), 0, 0])
        return self._descend(s + np.array([0, 0, 0.08]), s, z_safe) + [
            Waypoint(end, tol=0.01, stall_ok=True, max_steps=50),
            Waypoint(end + np.array([side * 0.03, 0, 0.0]), tol=0.015),
            Waypoint(end + np.array([side * 0.03, 0, 0.09]), tol=0.02)]

    def _plan_move_slider_left(self, rng: np.random.Generator, z_safe: float) -> list[Waypoint]:
        """Slide the door to the left end."""
        return self._plan_slider(rng, z_safe, True)

    def _plan_move_slider_right(self, rng: np.random.Generator, z_safe: float) -> list[Waypoint]:
        """Slide the door to the right end."""
        return self._plan_slider(rng, z_safe, False)

    def _plan_button(self, rng: np.random.Generator, z_safe: float) -> list[Waypoint]:
        """Press the button cap down to its stop with closed fingers, then lift."""
        b = self.env.button_origin + np.array([rng.uniform(-0.01, 0.01), rng.uniform(-0.01, 0.01), 0])
        top = self.env.button_origin[2] + S.BUTTON_CAP_HEIGHT
        above = np.array([b[0], b[1], top + 0.07 + rng.uniform(0, 0.03)])
        press = np.array([b[0], b[1], top - S.JOINT_LIMITS["base__button"][1] + FINGER_TIP_BELOW_TCP - 0.006])
        yaw = self._hand_yaw_clear_of_blocks(b, press[2] + HAND_BOTTOM_ABOVE_TCP)
        return [Waypoint(np.array([above[0], above[1], z_safe]), tol=0.02, yaw=yaw),
                Waypoint(above, tol=0.015, yaw=yaw),
                Waypoint(press, tol=0.006, stall_ok=True, max_steps=15, yaw=yaw), Waypoint(above, tol=0.02, yaw=yaw)]

    def _hand_yaw_clear_of_blocks(self, xy: np.ndarray, z_bottom: float) -> float | None:
        """None (the canonical yaw, hand along x) unless a block rising above z_bottom, e.g. a
        stack beside the button, is under the hand there; then yaw 0 (hand along y) if that
        one is clear."""
        def hits(half_x: float, half_y: float) -> bool:
            for name in BLOCK_NAMES:
                pos, _ = BP.block_pose(self.env, name)
                if pos[2] + BP.H > z_bottom and abs(pos[0] - xy[0]) < half_x + BP.BLOCK_REACH \
                        and abs(pos[1] - xy[1]) < half_y + BP.BLOCK_REACH:
                    return True
            return False

        if not hits(*HAND_HALF) or hits(*HAND_HALF[::-1]):
            return None
        return 0.0

    def _plan_turn_on_led(self, rng: np.random.Generator, z_safe: float) -> list[Waypoint]:
        """The LED toggles on a press."""
        return self._plan_button(rng, z_safe)

    def _plan_turn_off_led(self, rng: np.random.Generator, z_safe: float) -> list[Waypoint]:
        """The LED toggles on a press."""
        return self._plan_button(rng, z_safe)

    def _plan_switch(self, rng: np.random.Generator, z_safe: float, on: bool) -> list[Waypoint]:
        """Drop beside the switch knob and push it along x past its end stop."""
        k, _ = self.env.link_pose("switch_link")
        q = self.env._joint("base__switch")
        side = -1.0 if on else 1.0  # push from the left (-x) side to turn on
        z = k[2] + S.SWITCH_KNOB[2] / 2 + rng.uniform(-0.006, 0.006)
        s = np.array([k[0] + side * 0.035, k[1] + rng.uniform(-0.008, 0.008), z])
        travel = (S.JOINT_LIMITS["base__switch"][1] - q) if on else q
        end = s + np.array([-side * (travel + 0.025), 0, 0])
        return self._descend(s + np.array([0, 0, 0.08]), s, z_safe) + [
            Waypoint(end, tol=0.008, stall_ok=True),
            Waypoint(end + np.array([side * 0.02, 0, 0.08]), tol=0.02)]

    def _plan_turn_on_lightbulb(self, rng: np.random.Generator, z_safe: float) -> list[Waypoint]:
        """Push the switch up to its on end."""
        return self._plan_switch(rng, z_safe, True)

    def _plan_turn_off_lightbulb(self, rng: np.random.Generator, z_safe: float) -> list[Waypoint]:
        """Push the switch back to its off end."""
        return self._plan_switch(rng, z_safe, False)

    # ------------------------------------------------------------------ control
    def act(self, obs_or_info: dict | None = None) -> np.ndarray:
        """Next 7-d relative action (P-control of the env's target pose toward the waypoint)."""
        env = self.env
        tcp, _ = env.tcp_pose()
        while not self.done:
            wp = self._wps[self._i]
            if callable(wp):  # a deferred leg: plan it from the state reached now
                self._wps[self._i:self._i + 1] = wp()
                self._n, self._stall = 0, 0
                continue
            err_t = wp.pos - env.target_pos
            err = np.linalg.norm(wp.pos - tcp)
            moved = np.inf if self._last_tcp is None else np.linalg.norm(tcp - self._last_tcp)
            waiting = (wp.yaw is not None and abs(_wrap(wp.yaw - env.target_euler[2])) > 0.03) \
                or self._n < wp.hold  # still turning the wrist or letting the fingers move
            still = np.linalg.norm(err_t) < 1e-3 and moved < 1e-3 and not waiting
            self._stall = self._stall + 1 if still else 0
            if waiting:
                err = np.inf
            if err < wp.tol or self._n >= wp.max_steps or self._stall >= (2 if wp.stall_ok else 4):
                self._i += 1
                self._n = 0
                self._stall = 0
                continue
            break
        self._last_tcp = tcp
        self._steps += 1
        self._n += 1
        euler = CANON_EULER
        speed = self._speed
        if self.done:
            last = next((w for w in reversed(self._wps) if isinstance(w, Waypoint)), None)
            wp_pos, grip = env.target_pos, (last.gripper if last is not None else -1.0)
            if last is not None and last.yaw is not None:
                euler = np.array([np.pi, 0.0, last.yaw])
        else:
            wp = self._wps[self._i]
            wp_pos, grip, speed = wp.pos, wp.gripper, self._speed * wp.speed
            if wp.yaw is not None:
                euler = np.array([np.pi, 0.0, wp.yaw])
        a = np.zeros(7)
        a[:3] = np.clip((wp_pos - env.target_pos) / env.cfg.max_rel_pos, -speed, speed)
        a[3:6] = np.clip(_wrap(euler - env.target_euler) / env.cfg.max_rel_orn, -1.0, 1.0)
        a[6] = grip
        return a
