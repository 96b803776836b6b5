"""Programmatic play-table world: URDF text for the desk and a primitive-visual Panda.

The layout follows CALVIN's table (drawer under the desk top, a sliding door on a cabinet at
the back, a button with a green LED, a switch driving a light bulb, three blocks) in CALVIN's
world frame (robot base at (-0.34, -0.46, 0.24)), but every shape and number here is our own.
"""

from __future__ import annotations

import hashlib
import re
import tempfile
from pathlib import Path

import pybullet_data

from platform.files import atomic_write_text

# CALVIN's robot base position (docs/calvin.md, "Robot"); the desk is built around it.
ROBOT_BASE_POS = (-0.34, -0.46, 0.24)
DESK_TOP_Z = 0.43
PLANK_TOP_Z = 0.44

# Joint limits in CALVIN's scaled ranges (docs/calvin.md, "Joint ranges").
JOINT_LIMITS = {
    "base__slide": (0.0, 0.28),
    "base__drawer": (0.0, 0.22),
    "base__button": (0.0, 0.02),
    "base__switch": (0.0, 0.088),
}
# scene_obs[0:4] order follows CALVIN: doors (slide, drawer), buttons, switches.
SCENE_JOINTS = ("base__slide", "base__drawer", "base__button", "base__switch")
BLOCKS = ("red", "blue", "pink")
BLOCK_COLORS = {"red": (0.85, 0.1, 0.1, 1.0), "blue": (0.1, 0.25, 0.85, 1.0), "pink": (0.95, 0.45, 0.75, 1.0)}
LIGHT_ON = {"led": (0.1, 0.9, 0.1, 1.0), "lightbulb": (1.0, 0.9, 0.1, 1.0)}
LIGHT_OFF = (1.0, 1.0, 1.0, 1.0)  # CALVIN paints lights white when off

# Joint origins (world, table base at the origin) and handle geometry the expert relies on.
SLIDE_ORIGIN = (0.0, 0.105, 0.505)  # door centre at joint 0; axis -x (larger = further left)
SLIDE_HANDLE_OFFSET = (0.0, -0.065, 0.0)  # vertical bar in front of the door
DRAWER_ORIGIN = (0.19, -0.225, 0.325)  # front panel centre when closed; axis -y
DRAWER_HANDLE_OFFSET = (0.0, -0.07, 0.04)  # bar 7 cm proud, near the panel top so the hand clears it
BUTTON_ORIGIN = (-0.38, -0.10, 0.45)  # axis -z
BUTTON_CAP_HEIGHT = 0.03
SWITCH_ORIGIN = (0.10, -0.10, 0.44)  # axis +x
SWITCH_KNOB = (0.02, 0.03, 0.05)
LED_POS = (-0.38, 0.02, 0.44)
# The 34-task table moves button and LED 5 cm further left: a block pushed left 10+ cm from
# the left table spot (CALVIN's push threshold) otherwise ends against the housing or the LED,
# and no later task can start from it cleanly (the oracle wants table-only contacts).
OPEN_CABINET_BUTTON_SHIFT_X = -0.05

BULB_POS = (0.0, 0.22, 0.65)
OPEN_CABINET_BULB_POS = (0.0, 0.33, 0.63)  # on top of the back wall


def button_origin(open_cabinet: bool) -> tuple[float, float, float]:
    """The button joint's origin on the 8-task (False) or 34-task (True) table."""
    x, y, z = BUTTON_ORIGIN
    return (x + OPEN_CABINET_BUTTON_SHIFT_X if open_cabinet else x, y, z)


def led_pos(open_cabinet: bool) -> tuple[float, float, float]:
    """The LED's position on the 8-task (False) or 34-task (True) table."""
    x, y, z = LED_POS
    return (x + OPEN_CABINET_BUTTON_SHIFT_X if open_cabinet else x, y, z)


# Free desk area for blocks, clear of the button, switch, drawer handle and slider path.
BLOCK_REGION = ((-0.26, 0.02), (-0.16, -0.02))
BLOCK_MIN_DIST = 0.085

# Surfaces (world xy extents) the symbolic layer classifies blocks by.
DESK_XY = ((-0.55, 0.45), (-0.20, 0.35))
PLANK_XY = ((-0.45, 0.15), (0.12, 0.33))
SLIDER_SPLIT_X = -0.15  # cabinet floor left of this is slider_left, right of it slider_right
# Our counterparts of CALVIN's block spots (docs/calvin.md, "Scene reset from a symbolic state"; CALVIN's coordinates belong to its
# own desk): table spots 22 cm apart in front of the cabinet, clear of button, LED and switch,
# so that a block can be pushed 10+ cm either way; a third spot for a third table block.
TABLE_SPOTS = ((-0.20, -0.045), (0.02, -0.045), (-0.09, -0.10))
# One spot on each side of the cabinet floor; a second block on the same side sits one step on.
SLIDER_SPOTS = {"slider_left": (-0.30, 0.20), "slider_right": (0.0, 0.20)}
SLIDER_SPOT_STEP = {"slider_left": -0.08, "slider_right": 0.08}
# Drawer tray, relative to the drawer's front panel centre (DRAWER_ORIGIN - joint * y).
DRAWER_FLOOR_Z = -0.045
DRAWER_WIDTH_OPEN_CABINET = 0.40  # the 34-task table's drawer (the 8-task one is 0.30 wide)
DRAWER_TRAY_XY = ((-0.18, 0.18), (0.01, 0.30))  # inside the side walls of the 34-task drawer
DRAWER_SPOT_Y = 0.085  # in front of the desk edge when the drawer is open
# Where push_into_drawer drops a block off the desk front edge: the pushing fingers clear the
# switch knob (x <= 0.21 when on) and the block lands clear of the drawer's side wall (0.32).
DRAWER_DROP_X = 0.235


def asset_dir(override: str = "") -> Path:
    """Return (and create) the cache folder for generated URDFs."""
    d = Path(override) if override else Path(tempfile.gettempdir()) / "mdt_playtable_assets"
    d.mkdir(parents=True, exist_ok=True)
    return d


def _cached(name: str, text: str, override: str) -> Path:
    """Store text under a content-hashed name and return its path (reused if present)."""
    h = hashlib.sha1(text.encode()).hexdigest()[:10]
    path = asset_dir(override) / f"{name}_{h}.urdf"
    if not path.exists():
        atomic_write_text(path, text)
    return path


def _v(t: tuple[float, ...]) -> str:
    """Format a tuple for URDF attributes."""
    return " ".join(f"{x:.5f}" for x in t)


def _box(size: tuple[float, float, float], xyz: tuple[float, float, float], rgba: tuple[float, ...] | None,
         collide: bool = True, material: str = "") -> str:
    """One box as a visual (+ collision) element."""
    out = ""
    if rgba is not None:
        out += (f'<visual><origin xyz="{_v(xyz)}"/><geometry><box size="{_v(size)}"/></geometry>'
                f'<material name="{material or "m" + hashlib.md5(str(rgba).encode()).hexdigest()[:6]}">'
                f'<color rgba="{_v(rgba)}"/></material></visual>')
    if collide:
        out += f'<collision><origin xyz="{_v(xyz)}"/><geometry><box size="{_v(size)}"/></geometry></collision>'
    return out


def _inertial(mass: float, i: float = 1e-3) -> str:
    """A simple diagonal inertial block."""
    return (f'<inertial><mass value="{mass}"/><inertia ixx="{i}" ixy="0" ixz="0" iyy="{i}" iyz="0" '
            f'izz="{i}"/></inertial>')


def _sub(a: tuple[float, ...], b: tuple[float, ...]) -> tuple[float, ...]:
    """Elementwise a - b."""
    return tuple(x - y for x, y in zip(a, b, strict=True))


WOOD = (0.72, 0.55, 0.38, 1.0)
DARK = (0.35, 0.25, 0.18, 1.0)
GREY = (0.5, 0.5, 0.52, 1.0)
METAL = (0.8, 0.8, 0.82, 1.0)


def table_urdf_text(open_cabinet: bool = False) -> str:
    """URDF of the desk with drawer, sliding door, button, switch, LED, bulb and plank.

    open_cabinet: the 34-task table's variant: no roof on the cabinet (bulb on its back wall),
    so that a top-down grasp fits inside it, a wider drawer, and button and LED 5 cm further
    left; the articulated (8-task) table keeps the old layout so that its default dataset
    stays the same.
    """
    base = ""
    base += _box((1.0, 0.55, 0.04), (-0.05, 0.075, 0.41), WOOD)  # desk top, y in [-0.20, 0.35]
    for x in (-0.52, 0.42):
        for y in (-0.17, 0.32):
            base += _box((0.05, 0.05, 0.39), (x, y, 0.195), DARK)
    # cabinet at the back: walls and top; its floor is plank_link
    base += _box((0.60, 0.02, 0.17), (-0.15, 0.33, 0.515), DARK)
    base += _box((0.02, 0.22, 0.17), (-0.46, 0.23, 0.515), DARK)
    base += _box((0.02, 0.22, 0.17), (0.16, 0.23, 0.515), DARK)
    if not open_cabinet:
        base += _box((0.64, 0.24, 0.02), (-0.15, 0.22, 0.61), DARK)
    base += _box((0.08, 0.08, 0.02), _sub(button_origin(open_cabinet), (0, 0, 0.01)), GREY)  # button housing
    base += _box((0.16, 0.03, 0.01), (0.145, -0.10, 0.435), GREY)  # switch rail

    links = [f'<link name="base_link">{_inertial(0.0)}{base}</link>']
    joints = []

    def child(name: str, jname: str, jtype: str, origin: tuple, axis: tuple, lim: tuple | None,
              body: str, mass: float) -> None:
        links.append(f'<link name="{name}">{_inertial(mass)}{body}</link>')
        limit = (f'<limit lower="{lim[0]}" upper="{lim[1]}" effort="1000" velocity="10"/>'
                 if lim else "")
        joints.append(
            f'<joint name="{jname}" type="{jtype}"><parent link="base_link"/><child link="{name}"/>'
            f'<origin xyz="{_v(origin)}"/><axis xyz="{_v(axis)}"/>{limit}'
            f'<dynamics damping="1.0" friction="0.0"/></joint>')

    # drawer: front panel, tray, handle bar on two standoffs (6 cm gap for a closed gripper)
    hy, hz = DRAWER_HANDLE_OFFSET[1], DRAWER_HANDLE_OFFSET[2]
    # the 34-task drawer is wider so that fingers fit beside a block dropped into it
    w = DRAWER_WIDTH_OPEN_CABINET if open_cabinet else 0.30
    drawer = _box((w, 0.01, 0.12), (0, 0, 0), WOOD)
    drawer += _box((w - 0.02, 0.30, 0.01), (0, 0.155, -0.05), WOOD)
    drawer += _box((0.01, 0.30, 0.08), (-(w / 2 - 0.015), 0.155, -0.01), WOOD)
    drawer += _box((0.01, 0.30, 0.08), (w / 2 - 0.015, 0.155, -0.01), WOOD)
    drawer += _box((w - 0.02, 0.01, 0.08), (0, 0.30, -0.01), WOOD)
    drawer += _box((0.14, 0.015, 0.015), (0, hy, hz), METAL)
    for x in (-0.06, 0.06):
        drawer += _box((0.012, -hy, 0.012), (x, hy / 2, hz), METAL)
    child("drawer_link", "base__drawer", "prismatic", DRAWER_ORIGIN, (0, -1, 0),
          JOINT_LIMITS["base__drawer"], drawer, 1.0)

    # sliding door with a vertical handle bar (push it sideways with closed fingers)
    sy = SLIDE_HANDLE_OFFSET[1]
    door = _box((0.30, 0.01, 0.13), (0, 0, 0), (0.55, 0.4, 0.3, 1.0))
    door += _box((0.015, 0.015, 0.10), (0, sy, 0), METAL)
    for z in (-0.04, 0.04):
        door += _box((0.012, -sy, 0.012), (0, sy / 2, z), METAL)
    child("slide_link", "base__slide", "prismatic", SLIDE_ORIGIN, (-1, 0, 0),
          JOINT_LIMITS["base__slide"], door, 1.0)

    button = _box((0.05, 0.05, BUTTON_CAP_HEIGHT), (0, 0, BUTTON_CAP_HEIGHT / 2), (0.9, 0.9, 0.9, 1.0))
    child("button_link", "base__button", "prismatic", button_origin(open_cabinet), (0, 0, -1),
          JOINT_LIMITS["base__button"], button, 0.05)

    knob = _box(SWITCH_KNOB, (0, 0, SWITCH_KNOB[2] / 2), (0.15, 0.15, 0.15, 1.0))
    child("switch_link", "base__switch", "prismatic", SWITCH_ORIGIN, (1, 0, 0),
          JOINT_LIMITS["base__switch"], knob, 0.05)

    child("led_link", "base__led", "fixed", led_pos(open_cabinet), (0, 0, 1), None,
          _box((0.04, 0.04, 0.02), (0, 0, 0), LIGHT_OFF, material="led"), 0.01)
    child("light_link", "base__light", "fixed", OPEN_CABINET_BULB_POS if open_cabinet else BULB_POS,
          (0, 0, 1), None,
          f'<visual><geometry><sphere radius="0.03"/></geometry><material name="bulb">'
          f'<color rgba="{_v(LIGHT_OFF)}"/></material></visual>', 0.01)
    child("plank_link", "base__plank", "fixed", (-0.15, 0.225, PLANK_TOP_Z - 0.005), (0, 0, 1), None,
          _box((0.60, 0.21, 0.01), (0, 0, 0), WOOD), 0.01)
    return '<?xml version="1.0"?>\n<robot name="playtable">' + "".join(links) + "".join(joints) + "</robot>\n"


# Primitive stand-ins for the Panda's visual meshes, in each link's frame: (kind, dims, xyz, rpy).
_PANDA_PRIMS: dict[str, list[tuple[str, tuple, tuple, tuple]]] = {
    "panda_link0": [("cyl", (0.07, 0.16), (-0.02, 0, 0.08), (0, 0, 0))],
    "panda_link1": [("cyl", (0.06, 0.22), (0, -0.02, -0.11), (0, 0, 0))],
    "panda_link2": [("cyl", (0.06, 0.20), (0, -0.07, 0.02), (1.5708, 0, 0))],
    "panda_link3": [("cyl", (0.06, 0.16), (0.02, 0.0, -0.08), (0, 0, 0))],
    "panda_link4": [("cyl", (0.06, 0.14), (-0.03, 0.04, 0.0), (0, 0, 0))],
    "panda_link5": [("cyl", (0.055, 0.24), (0, 0.03, -0.12), (0, 0, 0))],
    "panda_link6": [("box", (0.14, 0.09, 0.09), (0.04, 0, 0), (0, 0, 0))],
    "panda_link7": [("cyl", (0.05, 0.08), (0, 0, 0.05), (0, 0, 0))],
    "panda_hand": [("box", (0.05, 0.2, 0.07), (0, 0, 0.035), (0, 0, 0))],
    "panda_leftfinger": [("box", (0.02, 0.012, 0.05), (0, 0.012, 0.027), (0, 0, 0))],
    "panda_rightfinger": [("box", (0.02, 0.012, 0.05), (0, -0.012, 0.027), (0, 0, 0))],
}
_ARM_RGBA = {"panda_hand": (0.2, 0.2, 0.2, 1.0), "panda_leftfinger": (0.15, 0.15, 0.15, 1.0),
             "panda_rightfinger": (0.15, 0.15, 0.15, 1.0)}


def panda_urdf_path(simple_visuals: bool, override: str = "") -> Path:
    """Path of the Panda URDF (pybullet_data's), rewritten with absolute mesh paths and,
    when simple_visuals, primitive visual shapes (collision geometry unchanged)."""
    src = Path(pybullet_data.getDataPath()) / "franka_panda" / "panda.urdf"
    text = src.read_text()
    text = text.replace("package://meshes/", str(src.parent / "meshes") + "/")
    if simple_visuals:
        def repl_link(m: re.Match) -> str:
            name = m.group(1)
            body = re.sub(r"<visual>.*?</visual>", "", m.group(2), flags=re.S)
            vis = ""
            rgba = _ARM_RGBA.get(name, (0.92, 0.92, 0.92, 1.0))
            for kind, dims, xyz, rpy in _PANDA_PRIMS.get(name, []):
                geo = (f'<cylinder radius="{dims[0]}" length="{dims[1]}"/>' if kind == "cyl"
                       else f'<box size="{_v(dims)}"/>')
                vis += (f'<visual><origin xyz="{_v(xyz)}" rpy="{_v(rpy)}"/><geometry>{geo}</geometry>'
                        f'<material name="pm_{name}"><color rgba="{_v(rgba)}"/></material></visual>')
            return f'<link name="{name}">{vis}{body}</link>'
        text = re.sub(r'<link name="([^"]+)">(.*?)</link>', repl_link, text, flags=re.S)
    return _cached("panda_simple" if simple_visuals else "panda_mesh", text, override)


def table_urdf_path(override: str = "", open_cabinet: bool = False) -> Path:
    """Path of the generated play-table URDF."""
    return _cached("playtable", table_urdf_text(open_cabinet), override)
