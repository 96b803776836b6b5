"""Symbolic states on the play table: which states a chain starts from, how a state becomes a
scene (scene_obs), and how a scene reads back as a state.

The keys and values are CALVIN's (platform/calvin/rules.py; docs/calvin.md, "Symbolic state" and
"Scene reset from a symbolic state").
"""

from __future__ import annotations

import numpy as np

from platform.calvin import rules as R
from platform.envs.playtable import scene as S

Symbolic = dict
BLOCK_NAMES = R.BLOCK_NAMES


def random_symbolic_state(rng: np.random.Generator, task_set_name: str = "articulated") -> Symbolic:
    """A uniformly drawn initial state of the articulated (16) or CALVIN (192) set."""
    states = R.articulated_states() if task_set_name == "articulated" else R.initial_states()
    return states[int(rng.integers(len(states)))]


# ---------------------------------------------------------------------------- physical layer
BLOCK_HALF = 0.025  # half the default block edge (PlayTableConfig.block_size = 0.05)
TABLE_Z = S.DESK_TOP_Z + BLOCK_HALF + 0.0005
SLIDER_Z = S.PLANK_TOP_Z + BLOCK_HALF + 0.0005


def sample_block_poses(rng: np.random.Generator, n: int = 3) -> np.ndarray:
    """(n, 6) block poses on the free desk area, pairwise at least BLOCK_MIN_DIST apart."""
    (x0, x1), (y0, y1) = S.BLOCK_REGION
    z = S.DESK_TOP_Z + 0.025 + 0.0005
    for _ in range(1000):
        xy = np.stack([rng.uniform(x0, x1, n), rng.uniform(y0, y1, n)], axis=1)
        d = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.eye(n) * 9
        if d.min() >= S.BLOCK_MIN_DIST:
            break
    # CALVIN's eval draws yaw from pi/2 +- pi/8 (docs/calvin.md, "Scene reset from a symbolic state")
    yaw = rng.uniform(np.pi / 2 - np.pi / 8, np.pi / 2 + np.pi / 8, n)
    out = np.zeros((n, 6))
    out[:, :2] = xy
    out[:, 2] = z
    out[:, 5] = (yaw + np.pi) % (2 * np.pi) - np.pi
    return out


def drawer_spots(drawer_q: float) -> list[tuple[float, float, float]]:
    """Block centres on the drawer floor (the part in front of the desk when open)."""
    x, y, z = S.DRAWER_ORIGIN
    floor = z + S.DRAWER_FLOOR_Z + BLOCK_HALF + 0.0005
    return [(x + dx, y - drawer_q + S.DRAWER_SPOT_Y, floor) for dx in (0.0, -0.08, 0.08)]


def scene_obs_from_symbolic(sym: Symbolic, rng: np.random.Generator, jitter: bool = False) -> np.ndarray:
    """(24,) scene_obs realising sym (docs/calvin.md, "Scene reset from a symbolic state": slider left 0.28, drawer open 0.22, bulb on
    => switch 0.088; blocks on shuffled table spots, on the cabinet spots, yaw pi/2 +- pi/8).

    States without block keys (the articulated ones) draw free block poses on the desk as the
    foundation did. jitter=True perturbs joints a little inside their symbolic value and block
    spots by up to 1.5 cm (play-data variety).
    """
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
    if not all(b in sym for b in BLOCK_NAMES):
        so[6:24] = sample_block_poses(rng).reshape(-1)
        return so
    where = {b: sym[b] for b in BLOCK_NAMES}
    bad = {b: v for b, v in where.items() if v not in R.DOMAINS[b] or v == "grasped"}
    if bad:
        raise ValueError(f"scene_obs_from_symbolic: cannot place block(s) {bad} (a grasped block needs "
                         f"the robot; use the expert's lift from a realisable state)")
    n_top, n_bottom = list(where.values()).count("stacked_top"), list(where.values()).count("stacked_bottom")
    if n_top != n_bottom or n_top > 1:
        raise ValueError(f"scene_obs_from_symbolic: stacked_top/stacked_bottom must pair up, got {where}")
    table_spots = [S.TABLE_SPOTS[i] for i in rng.permutation(len(S.TABLE_SPOTS))]
    used = {"slider_left": 0, "slider_right": 0, "drawer": 0}
    bottom_xy = None
    pos: dict[str, tuple[float, float, float]] = {}
    for b in sorted(BLOCK_NAMES, key=lambda b: where[b] == "stacked_top"):
        v = where[b]
        if v in ("table", "stacked_bottom"):
            x, y = table_spots.pop(0)
            pos[b] = (x, y, TABLE_Z)
            if v == "stacked_bottom":
                bottom_xy = (x, y)
        elif v == "stacked_top":
            pos[b] = (bottom_xy[0], bottom_xy[1], TABLE_Z + 2 * BLOCK_HALF + 0.001)
        elif v == "drawer":
            pos[b] = drawer_spots(so[1])[used["drawer"]]
            used["drawer"] += 1
        else:
            x, y = S.SLIDER_SPOTS[v]
            pos[b] = (x + S.SLIDER_SPOT_STEP[v] * used[v], y, SLIDER_Z)
            used[v] += 1
    yaw = rng.uniform(np.pi / 2 - np.pi / 8, np.pi / 2 + np.pi / 8, 3)
    for k, b in enumerate(BLOCK_NAMES):
        x, y, z = pos[b]
        if jitter and where[b] != "stacked_top":
            x, y = x + rng.uniform(-0.015, 0.015), y + rng.uniform(-0.015, 0.015)
        if where[b] == "stacked_top":
            yaw[k] = yaw[BLOCK_NAMES.index(next(o for o in BLOCK_NAMES if where[o] == "stacked_bottom"))]
        so[6 + 6 * k: 12 + 6 * k] = [x, y, z, 0.0, 0.0, yaw[k]]
    if jitter:  # a stacked top block follows its (jittered) bottom block
        for k, b in enumerate(BLOCK_NAMES):
            if where[b] == "stacked_top":
                kb = BLOCK_NAMES.index(next(o for o in BLOCK_NAMES if where[o] == "stacked_bottom"))
                so[6 + 6 * k: 8 + 6 * k] = so[6 + 6 * kb: 8 + 6 * kb]
    return so


def block_location(scene_obs: np.ndarray, block: str) -> str:
    """Symbolic place of one block from a scene_obs (grasped: in the air, held or falling)."""
    so = np.asarray(scene_obs, dtype=np.float64)
    k = BLOCK_NAMES.index(block)
    x, y, z = so[6 + 6 * k: 9 + 6 * k]
    (px0, px1), (py0, py1) = S.PLANK_XY
    if px0 <= x <= px1 and py0 <= y <= py1 and abs(z - SLIDER_Z) < 0.012:
        return "slider_left" if x < S.SLIDER_SPLIT_X else "slider_right"
    dx, dy, dz = S.DRAWER_ORIGIN
    q = so[1]
    (tx0, tx1), (ty0, ty1) = S.DRAWER_TRAY_XY
    floor = dz + S.DRAWER_FLOOR_Z + BLOCK_HALF
    if dx + tx0 <= x <= dx + tx1 and dy - q + ty0 <= y <= dy - q + ty1 and z < floor + 0.04:
        return "drawer"
    (dx0, dx1), (dy0, dy1) = S.DESK_XY
    if dx0 <= x <= dx1 and dy0 <= y <= dy1:
        if abs(z - TABLE_Z) < 0.012:
            return "table"
        if abs(z - TABLE_Z - 2 * BLOCK_HALF) < 0.015:
            for o in BLOCK_NAMES:
                ko = BLOCK_NAMES.index(o)
                if o != block and np.linalg.norm(so[6 + 6 * ko: 8 + 6 * ko] - [x, y]) < 0.045 \
                        and abs(so[8 + 6 * ko] - TABLE_Z) < 0.012:
                    return "stacked_top"
    if z < 0.2:
        return "floor"
    return "grasped"


def symbolic_from_scene_obs(scene_obs: np.ndarray, blocks: bool = True) -> Symbolic:
    """Symbolic state of a scene_obs in CALVIN's keys (joint thresholds at their midpoints);
    blocks=False gives only the 4 articulated keys."""
    so = np.asarray(scene_obs, dtype=np.float64)
    sym: Symbolic = {"led": int(round(so[5])), "lightbulb": int(round(so[4])),
                     "slider": "left" if so[0] > 0.14 else "right",
                     "drawer": "open" if so[1] > 0.11 else "closed"}
    if not blocks:
        return sym
    where = {b: block_location(so, b) for b in BLOCK_NAMES}
    for b, v in where.items():
        if v == "stacked_top":
            kb = BLOCK_NAMES.index(b)
            for o in BLOCK_NAMES:
                ko = BLOCK_NAMES.index(o)
                if o != b and where[o] == "table" and np.linalg.norm(so[6 + 6 * ko: 8 + 6 * ko]
                                                                    - so[6 + 6 * kb: 8 + 6 * kb]) < 0.045:
                    where[o] = "stacked_bottom"
    sym.update(where)
    sym["grasped"] = int(any(v == "grasped" for v in where.values()))
    return sym
