"""Waypoint plans of the scripted expert for CALVIN's 26 block tasks (rotate, push, lift, place,
stack, unstack, push into drawer), from privileged block poses.

Grasps are top-down with the hand yaw-aligned to the block (a cube: any multiple of 90 degrees
from its yaw works, the one nearest a comfortable wrist angle is taken). Pushes use the closed
fingers from the side. A plan entry may be a callable that returns further waypoints; the
expert calls it when it gets there, so later legs start from where the block really is.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pybullet as p

from platform.envs.playtable import scene as S
from platform.envs.playtable import states as T
from platform.envs.playtable.tasks import ROBOT

OPEN, CLOSE = 1.0, -1.0
H = T.BLOCK_HALF
CANON_YAW = np.pi / 2
Z_CABINET = 0.66  # travel height over the sliding door (top at 0.57) with a block in the hand
PUSH_DEPTH = 0.006  # TCP this far below the block centre while pushing (fingertips above desk)
FINGER_REACH = 0.035  # TCP to the face it pushes: half a block plus the finger pad
ROTATE_BY = np.radians(75)  # past CALVIN's 60 degree threshold, with room for slip
PUSH_BY = 0.135  # past CALVIN's 0.1 m threshold
DEFAULT_MAX_STEPS = 200
SLOW_LAST2, SLOW_LAST3 = 0.04, 0.06  # push_into_drawer: slow ends land the block near the desk
SWITCH_RAIL_X = (0.065, 0.225)  # scene.py's switch rail, which the knob slides along
BLOCK_REACH = H * np.sqrt(2) + 0.01  # a block's half diagonal (any yaw) plus a margin
HANDLE_CLEAR_X = 0.10 + 0.0075 + 0.015  # hand half length, handle bar half width, margin
MAX_STEPS = {"push_into_drawer": 320, "unstack_block": 240, "stack_block": 260, "place_in_slider": 240,
             "place_in_drawer": 240}


@dataclass
class Waypoint:
    """A TCP target with gripper command, reach tolerance and step budget."""

    pos: np.ndarray
    gripper: float = -1.0
    tol: float = 0.012
    max_steps: int = 40
    stall_ok: bool = False
    yaw: float | None = None  # hand yaw; None keeps the canonical top-down orientation
    hold: int = 0  # steps to stay here at least (let the gripper close or open)
    speed: float = 1.0  # scales the expert's speed toward this waypoint


Plan = list  # of Waypoint or Callable[[], list]


def block_pose(env, block: str) -> tuple[np.ndarray, float]:
    """World position and yaw of a block (privileged state)."""
    pos, orn = p.getBasePositionAndOrientation(env.blocks[block.removesuffix("_block")], physicsClientId=env.cid)
    return np.array(pos), float(p.getEulerFromQuaternion(orn)[2])


def slide_handle(env) -> np.ndarray:
    """World position of the sliding door's handle bar centre (privileged state)."""
    pos, _ = env.link_pose("slide_link")
    return pos + np.array(S.SLIDE_HANDLE_OFFSET)


def held_block(env) -> str | None:
    """The block the fingers hold (touched by the robot and by nothing else), if any."""
    info = env.get_info()
    for name, b in info["blocks"].items():
        bodies = {c[0] for c in b["contacts"]}
        if bodies == {ROBOT}:
            return name
    return None


def grasp_yaw(block_yaw: float, center: float = CANON_YAW) -> float:
    """The hand yaw aligned with a cube's faces (block_yaw + k pi/2) nearest `center`."""
    k = np.round((center - block_yaw) / (np.pi / 2))
    return float(block_yaw + k * np.pi / 2)


def finger_clearance(env, pos: np.ndarray, yaw: float, ignore: str) -> float:
    """Distance from the open fingertips (hand yaw `yaw` at pos) to the nearest other block."""
    axis = np.array([np.sin(yaw), -np.cos(yaw)])  # finger axis: world x at yaw pi/2
    tips = [pos[:2] + s * 0.05 * axis for s in (-1.0, 1.0)]
    others = [block_pose(env, b)[0] for b in T.BLOCK_NAMES if b != ignore]
    return min([np.linalg.norm(t - o[:2]) for t in tips for o in others if abs(o[2] - pos[2]) < 0.06]
               or [np.inf])


def clear_grasp_yaw(env, block: str, pos: np.ndarray, block_yaw: float) -> float:
    """A face-aligned hand yaw whose open fingers keep clear of the other blocks: the one nearest
    pi/2 unless a neighbour sits where its fingers would go down."""
    first = grasp_yaw(block_yaw)
    second = first - np.pi / 2 if first > CANON_YAW else first + np.pi / 2
    c1, c2 = finger_clearance(env, pos, first, block), finger_clearance(env, pos, second, block)
    return first if c1 >= 0.06 or c1 >= c2 else second


def _drawer_grasp_yaw(env, pos: np.ndarray, block_yaw: float) -> float:
    """The face-aligned hand yaw whose open fingertips stay farthest from the drawer's walls."""
    dx = S.DRAWER_ORIGIN[0]
    (tx0, tx1), _ = S.DRAWER_TRAY_XY
    x_walls, y_front = (dx + tx0, dx + tx1), _drawer_front_y(env)

    def clearance(yaw: float) -> float:
        axis = np.array([np.sin(yaw), -np.cos(yaw)])
        tips = [pos[:2] + s * 0.05 * axis for s in (-1.0, 1.0)]
        return min(min(t[0] - x_walls[0], x_walls[1] - t[0], t[1] - y_front) for t in tips)

    first = grasp_yaw(block_yaw)
    second = first - np.pi / 2 if first > CANON_YAW else first + np.pi / 2
    return first if clearance(first) >= min(0.02, clearance(second)) else second


def _drawer_front_y(env) -> float:
    """World y of the inside of the drawer's front panel."""
    return S.DRAWER_ORIGIN[1] - env._joint("base__drawer") + 0.005


def _carry(env, xy: np.ndarray, z_travel: float, yaw: float) -> Plan:
    """With the block in hand: rise to z_travel where the hand is, then travel above xy."""
    tcp, _ = env.tcp_pose()
    return [Waypoint(_v(tcp[0], tcp[1], max(z_travel, tcp[2])), CLOSE, tol=0.02, yaw=yaw),
            Waypoint(_v(xy[0], xy[1], z_travel), CLOSE, tol=0.02, yaw=yaw, max_steps=60)]


def _travel_z(env) -> float:
    """Travel height with a block in hand: over the door and cabinet walls from the cabinet."""
    tcp, _ = env.tcp_pose()
    return Z_CABINET if tcp[1] > 0.0 else 0.55


def _v(*xyz: float) -> np.ndarray:
    """A float array."""
    return np.array(xyz, dtype=np.float64)


def _grasp(pos: np.ndarray, yaw: float, z_above: float, rng: np.random.Generator) -> Plan:
    """Open above the block, descend with the hand aligned, close on it."""
    g = pos + _v(rng.uniform(-0.003, 0.003), rng.uniform(-0.003, 0.003), -0.004)
    return [Waypoint(_v(g[0], g[1], z_above), OPEN, tol=0.015, yaw=yaw, max_steps=60),
            Waypoint(g, OPEN, tol=0.006, yaw=yaw),
            Waypoint(g, CLOSE, tol=0.02, yaw=yaw, hold=6, max_steps=10)]


def _release(pos: np.ndarray, yaw: float, up: float) -> Plan:
    """Open the fingers at pos and back off upwards."""
    return [Waypoint(pos, OPEN, tol=0.02, yaw=yaw, hold=6, max_steps=10),
            Waypoint(pos + _v(0, 0, up), OPEN, tol=0.02, yaw=yaw)]


def _current_yaw(env) -> float:
    """The hand's commanded yaw."""
    return float(env.target_euler[2])


def _free_spot(env, spots: list[tuple[float, float]], ignore: str) -> tuple[float, float]:
    """The spot farthest from every block but `ignore`."""
    others = [block_pose(env, b)[0][:2] for b in T.BLOCK_NAMES if b != ignore]
    return max(spots, key=lambda s: min(np.linalg.norm(np.asarray(s) - o) for o in others))


def _ensure_held(env, rng: np.random.Generator, z_safe: float, prefer: str | None = None) -> tuple[Plan, str]:
    """Waypoints that leave some block in the hand (nothing if one is held already)."""
    held = held_block(env)
    if held is not None:
        return [], held
    so = env.get_scene_obs()
    table = [b for b in T.BLOCK_NAMES if T.block_location(so, b) == "table"]
    b = prefer if prefer in table else (table[0] if table else T.BLOCK_NAMES[0])
    pos, yaw = block_pose(env, b)
    gy = clear_grasp_yaw(env, b, pos, yaw)
    return _grasp(pos, gy, pos[2] + 0.10, rng) + [Waypoint(pos + _v(0, 0, 0.10), CLOSE, tol=0.015, yaw=gy)], b


# ---------------------------------------------------------------------------- task plans
def plan_rotate(env, block: str, direction: float, rng: np.random.Generator) -> Plan:
    """Grasp, lift a little, turn the wrist by 75 degrees, put down, let go (calvin: +-60)."""
    pos, yaw = block_pose(env, block)
    gy = grasp_yaw(yaw, CANON_YAW - direction * ROTATE_BY / 2)
    turned = gy + direction * (ROTATE_BY + rng.uniform(0.0, 0.08))
    up = pos + _v(0, 0, 0.03)
    down = pos + _v(0, 0, -0.002)
    return _grasp(pos, gy, pos[2] + 0.10, rng) + [
        Waypoint(up, CLOSE, tol=0.01, yaw=gy),
        Waypoint(up, CLOSE, tol=0.015, yaw=turned, max_steps=50),
        Waypoint(down, CLOSE, tol=0.008, yaw=turned, stall_ok=True)] + _release(down, turned, 0.10)


def _push_leg(start_block: np.ndarray, axis: int, direction: float, distance: float, yaw: float,
              slow_last: float = 0.0) -> Plan:
    """Closed fingers behind the block along `axis`, push it `distance`, back off and rise;
    the last `slow_last` metres at a third of the speed, so the block does not slide on."""
    z = start_block[2] - PUSH_DEPTH
    back = np.zeros(3)
    back[axis] = -direction
    s = start_block.copy()
    s[2] = z
    s = s + back * (FINGER_REACH + 0.025)
    e = start_block.copy()
    e[2] = z
    e = e + back * FINGER_REACH - back * distance
    push = [Waypoint(e, CLOSE, tol=0.008, yaw=yaw, stall_ok=True, max_steps=50)]
    if slow_last > 0.0:
        push = [Waypoint(e + back * min(slow_last, distance), CLOSE, tol=0.01, yaw=yaw, stall_ok=True,
                         max_steps=50),
                Waypoint(e, CLOSE, tol=0.008, yaw=yaw, stall_ok=True, max_steps=50, speed=0.35)]
    return [Waypoint(s + _v(0, 0, 0.08), CLOSE, tol=0.015, yaw=yaw, max_steps=60),
            Waypoint(s, CLOSE, tol=0.006, yaw=yaw)] + push + [
            Waypoint(e + back * 0.015, CLOSE, tol=0.01, yaw=yaw),
            Waypoint(e + back * 0.015 + _v(0, 0, 0.08), CLOSE, tol=0.02, yaw=yaw)]


def plan_push(env, block: str, direction: float, rng: np.random.Generator) -> Plan:
    """Push the block along x by 13.5 cm with the closed fingers side by side (hand yaw 0); the
    slow end keeps it from sliding on toward its neighbours or the button."""
    pos, _ = block_pose(env, block)
    pos = pos + _v(0, rng.uniform(-0.004, 0.004), 0)
    return _push_leg(pos, 0, direction, PUSH_BY + rng.uniform(0, 0.01), CANON_YAW, slow_last=SLOW_LAST2)


def _lane_entry_x(env, x: float) -> float | None:
    """None if a block at x can be pushed straight toward the robot into push_into_drawer's
    lane; else the nearest x (desk-wide) where it can: clear of the button housing and the
    switch rail (plus a block's half diagonal) and of the door handle (plus the hand)."""
    reach = BLOCK_REACH
    bx = env.button_origin[0]
    blocked = [(bx - 0.04 - reach, bx + 0.04 + reach), (SWITCH_RAIL_X[0] - reach, SWITCH_RAIL_X[1] + reach)]
    hx = slide_handle(env)[0]
    handle = (hx - HANDLE_CLEAR_X, hx + HANDLE_CLEAR_X)

    def inside(v: float, spans: list[tuple[float, float]]) -> bool:
        return any(lo < v < hi for lo, hi in spans)

    if not inside(x, blocked):
        return None
    edges = sorted({e + d for lo, hi in blocked + [handle] for e, d in ((lo, -0.005), (hi, 0.005))})
    ok = [e for e in edges if not inside(e, blocked + [handle]) and S.DESK_XY[0][0] + 0.08 < e < S.DESK_XY[0][1] - 0.08]
    return min(ok, key=lambda e: abs(e - x))


def plan_push_into_drawer(env, rng: np.random.Generator) -> Plan:
    """Push the table block in front of the drawer (toward the robot), along x past the switch,
    then off the desk front edge into the open drawer: three pushes (four when the block is in
    line with the button). The last two pushes end slowly, so the block stops where it should
    and tips into the drawer near the desk rather than tumbling to the front panel."""
    so = env.get_scene_obs()
    table = [b for b in T.BLOCK_NAMES if T.block_location(so, b) == "table"]
    block = min(table or T.BLOCK_NAMES, key=lambda b: abs(block_pose(env, b)[0][0] - S.DRAWER_DROP_X))
    lane_y = -0.16  # between the switch rail (y > -0.115) and the desk edge (y = -0.20)

    def leg0() -> Plan:
        # a block in line with the button housing or the switch rail would jam on it in leg 1:
        # push it along x clear of both first, and of the sliding door's handle bar, which the
        # hand would hit going down behind the block for leg 1
        pos, _ = block_pose(env, block)
        if pos[1] <= lane_y + 0.012:
            return []
        x = _lane_entry_x(env, pos[0])
        if x is None:
            return []
        return _push_leg(pos, 0, float(np.sign(x - pos[0])), abs(x - pos[0]), CANON_YAW)

    def leg1() -> Plan:
        pos, _ = block_pose(env, block)
        if pos[1] <= lane_y + 0.012:
            return []
        return _push_leg(pos, 1, -1.0, pos[1] - lane_y, CANON_YAW)

    def leg2() -> Plan:
        pos, _ = block_pose(env, block)
        d = S.DRAWER_DROP_X - pos[0]
        if abs(d) < 0.012:
            return []
        return _push_leg(pos, 0, float(np.sign(d)), abs(d) - 0.008, CANON_YAW, slow_last=SLOW_LAST2)

    def leg3() -> Plan:
        pos, _ = block_pose(env, block)
        # just past the edge: the block tips over and drops without flying to the far wall
        legs = _push_leg(pos, 1, -1.0, pos[1] - (S.DESK_XY[1][0] - 0.04), CANON_YAW, slow_last=SLOW_LAST3)
        return legs[:-2] + [Waypoint(legs[-3].pos + _v(0, 0, 0.12), CLOSE, tol=0.02, yaw=CANON_YAW)]

    return [leg0, leg1, leg2, leg3]


def plan_lift(env, block: str, source: str, rng: np.random.Generator) -> Plan:
    """Grasp the block where it is (table, cabinet or drawer) and lift it clear."""
    pos, yaw = block_pose(env, block)
    gy = clear_grasp_yaw(env, block, pos, yaw)
    if source == "drawer":
        gy = _drawer_grasp_yaw(env, pos, yaw)
    if source == "drawer" and (pos[1] > -0.30 or pos[1] < _drawer_front_y(env) + 0.065):
        # near the desk's front edge or the drawer's front panel the 20 cm wide hand must stay
        # nearly parallel to it; the closing fingers turn the cube into line (a cube at 45
        # degrees spans 7.1 cm, inside the 8 cm finger opening)
        gy = CANON_YAW + float(np.clip(grasp_yaw(yaw) - CANON_YAW, -0.15, 0.15))
    if source == "slider":
        out = [Waypoint(_v(pos[0], pos[1] - 0.1, Z_CABINET), OPEN, tol=0.02, yaw=gy, max_steps=60)]
        out += _grasp(pos, gy, Z_CABINET - 0.04, rng)
        return out + [Waypoint(_v(pos[0], pos[1], Z_CABINET), CLOSE, tol=0.015, yaw=gy)]
    if source == "drawer":
        above = max(pos[2] + 0.15, 0.45)
        return _grasp(pos, gy, above, rng) + [Waypoint(_v(pos[0], pos[1], above), CLOSE, tol=0.015, yaw=gy)]
    return _grasp(pos, gy, pos[2] + 0.10, rng) + [
        Waypoint(pos + _v(0, 0, 0.10 + rng.uniform(0, 0.03)), CLOSE, tol=0.015, yaw=gy)]


def plan_place_in_slider(env, rng: np.random.Generator, z_safe: float) -> Plan:
    """Carry the held block over the door into the cabinet and set it down on the side CALVIN's
    symbolic rule names (door left: slider_left, door right: slider_right, behind the door)."""
    pre, held = _ensure_held(env, rng, z_safe)
    side = "slider_left" if env._joint("base__slide") > 0.14 else "slider_right"
    x, y = S.SLIDER_SPOTS[side]
    so = env.get_scene_obs()
    if any(T.block_location(so, b) == side for b in T.BLOCK_NAMES if b != held):
        x += S.SLIDER_SPOT_STEP[side]
    x += rng.uniform(-0.01, 0.01)

    def rest() -> Plan:
        yaw = _current_yaw(env)
        tcp, _ = env.tcp_pose()
        down = _v(x, y, T.SLIDER_Z + 0.006)
        return [Waypoint(_v(tcp[0], tcp[1], Z_CABINET), CLOSE, tol=0.02, yaw=yaw),
                Waypoint(_v(x, y - 0.06, Z_CABINET), CLOSE, tol=0.02, yaw=yaw, max_steps=60),
                Waypoint(_v(x, y, Z_CABINET - 0.05), CLOSE, tol=0.015, yaw=yaw),
                Waypoint(down, CLOSE, tol=0.008, yaw=yaw, stall_ok=True)] + _release(down, yaw, 0.14)
    return pre + [rest]


def plan_place_in_drawer(env, rng: np.random.Generator, z_safe: float) -> Plan:
    """Carry the held block over the open drawer and set it down on the drawer floor."""
    pre, held = _ensure_held(env, rng, z_safe)
    spots = T.drawer_spots(env._joint("base__drawer"))
    so = env.get_scene_obs()
    n_in = sum(T.block_location(so, b) == "drawer" for b in T.BLOCK_NAMES if b != held)
    x, y, z = spots[min(n_in, len(spots) - 1)]

    def rest() -> Plan:
        yaw = _current_yaw(env)
        down = _v(x + rng.uniform(-0.01, 0.01), y + rng.uniform(-0.01, 0.01), z + 0.008)
        return _carry(env, down, _travel_z(env), yaw) + [
            Waypoint(_v(down[0], down[1], 0.47), CLOSE, tol=0.02, yaw=yaw, max_steps=60),
            Waypoint(down, CLOSE, tol=0.008, yaw=yaw, stall_ok=True)] + _release(down, yaw, 0.15)
    return pre + [rest]


def plan_stack(env, rng: np.random.Generator, z_safe: float) -> Plan:
    """Set the held block down on top of a block that lies on the table."""
    pre, held = _ensure_held(env, rng, z_safe)

    def rest() -> Plan:
        so = env.get_scene_obs()
        base = [b for b in T.BLOCK_NAMES if b != held and T.block_location(so, b) == "table"]
        if not base:
            return []
        tcp, _ = env.tcp_pose()
        target = min(base, key=lambda b: np.linalg.norm(block_pose(env, b)[0][:2] - tcp[:2]))
        pos, _ = block_pose(env, target)
        yaw = _current_yaw(env)
        down = pos + _v(0, 0, 2 * H + 0.006)
        return _carry(env, down, max(_travel_z(env), down[2] + 0.08), yaw) + [
                Waypoint(down + _v(0, 0, 0.08), CLOSE, tol=0.012, yaw=yaw, max_steps=60),
                Waypoint(down, CLOSE, tol=0.006, yaw=yaw, stall_ok=True)] + _release(down, yaw, 0.10)
    return pre + [rest]


def plan_unstack(env, rng: np.random.Generator) -> Plan:
    """Lift the top block off the stack and put it down on a free table spot."""
    so = env.get_scene_obs()
    tops = [b for b in T.BLOCK_NAMES if T.block_location(so, b) == "stacked_top"]
    top = tops[0] if tops else max(T.BLOCK_NAMES, key=lambda b: block_pose(env, b)[0][2])
    pos, yaw = block_pose(env, top)
    gy = clear_grasp_yaw(env, top, pos, yaw)
    sx, sy = _free_spot(env, list(S.TABLE_SPOTS), top)
    down = _v(sx, sy, T.TABLE_Z + 0.004)
    return _grasp(pos, gy, pos[2] + 0.10, rng) + [
        Waypoint(pos + _v(0, 0, 0.10), CLOSE, tol=0.015, yaw=gy),
        Waypoint(down + _v(0, 0, 0.08), CLOSE, tol=0.015, yaw=gy, max_steps=60),
        Waypoint(down, CLOSE, tol=0.008, yaw=gy, stall_ok=True)] + _release(down, gy, 0.10)


def plan(env, task: str, rng: np.random.Generator, z_safe: float) -> Plan:
    """Waypoints (and deferred legs) solving one block task from the current state."""
    parts = task.split("_")
    if parts[0] == "rotate":
        return plan_rotate(env, f"{parts[1]}_block", 1.0 if parts[3] == "left" else -1.0, rng)
    if parts[0] == "push" and task != "push_into_drawer":
        return plan_push(env, f"{parts[1]}_block", 1.0 if parts[3] == "right" else -1.0, rng)
    if parts[0] == "lift":
        return plan_lift(env, f"{parts[1]}_block", parts[3], rng)
    planners: dict[str, Callable[[], Plan]] = {
        "push_into_drawer": lambda: plan_push_into_drawer(env, rng),
        "place_in_slider": lambda: plan_place_in_slider(env, rng, z_safe),
        "place_in_drawer": lambda: plan_place_in_drawer(env, rng, z_safe),
        "stack_block": lambda: plan_stack(env, rng, z_safe),
        "unstack_block": lambda: plan_unstack(env, rng),
    }
    if task not in planners:
        raise ValueError(f"no scripted plan for task {task!r}")
    return planners[task]()
