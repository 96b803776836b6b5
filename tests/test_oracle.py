"""Specs of the 34-task oracle (CALVIN's success tests, docs/calvin.md, "The 34 tasks and their success tests") on teleported scenes.

Each category gets success and failure cases: blocks and the hand are put in place with
pybullet resets (no stepping), then contacts are recomputed and the oracle judges the pair of
get_info() snapshots, as CALVIN's Tasks does between start_info and end_info.
"""

from __future__ import annotations

import copy

import numpy as np
import pybullet as p
import pytest

from platform.config.playtable import PlayTableConfig
from platform.envs.playtable import scene as S
from platform.envs.playtable import states as ST
from platform.envs.playtable import tasks as T
from platform.envs.playtable.env import (
    ARM_JOINTS,
    FINGER_JOINTS,
    NEUTRAL_JOINTS,
    TCP_LINK,
    PlayTableEnv,
)

STATE = {"led": 0, "lightbulb": 0, "slider": "right", "drawer": "open", "red_block": "table",
         "blue_block": "table", "pink_block": "slider_left", "grasped": 0}
ORACLE = T.TaskOracle()


@pytest.fixture(scope="module")
def env():
    e = PlayTableEnv(PlayTableConfig(image_size_static=32, image_size_gripper=32, task_set="all"))
    yield e
    e.close()


@pytest.fixture
def scene(env):
    env.reset(seed=0, state={"symbolic": STATE}, render=False)
    return env


def _put(env, block: str, pos, yaw: float = np.pi / 2, roll: float = 0.0, vel=(0, 0, 0)) -> None:
    """Teleport a block (name without _block) to pos with the given yaw / roll and velocity."""
    p.resetBasePositionAndOrientation(env.blocks[block], list(pos), p.getQuaternionFromEuler([roll, 0, yaw]),
                                      physicsClientId=env.cid)
    p.resetBaseVelocity(env.blocks[block], list(vel), [0, 0, 0], physicsClientId=env.cid)


def _hold(env, block: str, pos) -> None:
    """Teleport block and hand so that the closed fingers hold the block at pos."""
    _put(env, block, pos)
    q = p.calculateInverseKinematics(env.robot, TCP_LINK, [pos[0], pos[1], pos[2] - 0.004],
                                     p.getQuaternionFromEuler([np.pi, 0, np.pi / 2]), maxNumIterations=200,
                                     physicsClientId=env.cid)
    for j, v in zip(ARM_JOINTS, q, strict=False):
        p.resetJointState(env.robot, j, v, physicsClientId=env.cid)
    for j in FINGER_JOINTS:
        p.resetJointState(env.robot, j, 0.024, physicsClientId=env.cid)


def _release(env) -> None:
    """Hand back to the neutral pose, fingers open, away from every block."""
    for j, v in zip(ARM_JOINTS, NEUTRAL_JOINTS, strict=True):
        p.resetJointState(env.robot, j, float(v), physicsClientId=env.cid)
    for j in FINGER_JOINTS:
        p.resetJointState(env.robot, j, 0.04, physicsClientId=env.cid)


def _info(env) -> dict:
    """A deep copy of get_info() with contacts recomputed for the teleported scene."""
    env.refresh_contacts()
    env._update_lights()
    return copy.deepcopy(env.get_info())


def _red(env) -> np.ndarray:
    """Current red block position."""
    return np.array(p.getBasePositionAndOrientation(env.blocks["red"], physicsClientId=env.cid)[0])


def _yaw(env, block: str) -> float:
    """Current yaw of a block."""
    orn = p.getBasePositionAndOrientation(env.blocks[block], physicsClientId=env.cid)[1]
    return p.getEulerFromQuaternion(orn)[2]


def test_rotate_needs_60_degrees_about_z_little_tilt_and_little_displacement(scene):
    env = scene
    start = _info(env)
    red, yaw = _red(env), _yaw(env, "red")
    _put(env, "red", red, yaw=yaw + np.radians(70))
    assert ORACLE.get_task_info(start, _info(env)) == {"rotate_red_block_left"}
    _put(env, "red", red, yaw=yaw - np.radians(70))
    assert ORACLE.get_task_info(start, _info(env)) == {"rotate_red_block_right"}
    _put(env, "red", red, yaw=yaw + np.radians(50))  # below the 60 degree threshold
    assert ORACLE.get_task_info(start, _info(env)) == set()
    _put(env, "red", red + [0, 0, 0.0005], yaw=yaw + np.radians(70), roll=np.radians(40))  # tilted
    assert "rotate_red_block_left" not in ORACLE.get_task_info(start, _info(env))
    _put(env, "red", red + [0.0, 0.12, 0.0], yaw=yaw + np.radians(70))  # moved more than 0.1 m
    assert "rotate_red_block_left" not in ORACLE.get_task_info(start, _info(env))
    _hold(env, "red", red + [0, 0, 0.03])  # turned in the hand, touching only the robot
    _put(env, "red", red + [0, 0, 0.03], yaw=yaw + np.radians(70))
    assert "rotate_red_block_left" not in ORACLE.get_task_info(start, _info(env))


def test_push_needs_10_cm_along_x_with_the_surface_contact_kept(scene):
    env = scene
    start = _info(env)
    red = _red(env)
    _put(env, "red", red + [0.12, 0, 0])
    assert ORACLE.get_task_info(start, _info(env)) == {"push_red_block_right"}
    _put(env, "red", red + [-0.12, 0, 0])
    assert ORACLE.get_task_info(start, _info(env)) == {"push_red_block_left"}
    _put(env, "red", red + [0.08, 0, 0])
    assert ORACLE.get_task_info(start, _info(env)) == set()
    _put(env, "red", red + [0.12, 0, 0.2])  # carried through the air: no surface contact at the end
    assert ORACLE.get_task_info(start, _info(env)) == set()


def test_slider_and_drawer_need_their_joint_thresholds(scene):
    env = scene
    start = _info(env)
    p.resetJointState(env.table, env.joint_idx["base__slide"], 0.16, physicsClientId=env.cid)
    p.resetJointState(env.table, env.joint_idx["base__drawer"], 0.09, physicsClientId=env.cid)
    assert ORACLE.get_task_info(start, _info(env)) == {"move_slider_left", "close_drawer"}
    p.resetJointState(env.table, env.joint_idx["base__slide"], 0.14, physicsClientId=env.cid)
    p.resetJointState(env.table, env.joint_idx["base__drawer"], 0.11, physicsClientId=env.cid)
    assert ORACLE.get_task_info(start, _info(env)) == set()


def test_lift_needs_the_robot_as_only_contact_and_the_named_start_surface(scene):
    env = scene
    start = _info(env)
    red = _red(env)
    _hold(env, "red", red + [0, 0, 0.06])
    assert ORACLE.get_task_info(start, _info(env)) == {"lift_red_block_table"}
    _hold(env, "red", red + [0, 0, 0.04])  # below the 0.05 m table threshold
    assert ORACLE.get_task_info(start, _info(env)) == set()
    _release(env)
    _put(env, "red", red + [0, 0, 0.10])  # thrown up, not held
    assert ORACLE.get_task_info(start, _info(env)) == set()
    # from the cabinet floor (plank_link) the threshold is 0.03 m
    pink = np.array(p.getBasePositionAndOrientation(env.blocks["pink"], physicsClientId=env.cid)[0])
    _hold(env, "pink", pink + [0, 0, 0.04])
    assert ORACLE.get_task_info(start, _info(env)) == {"lift_pink_block_slider"}
    # from the drawer (drawer_link)
    _release(env)
    x, y, z = ST.drawer_spots(0.22)[0]
    _put(env, "pink", (x, y, z - 0.0015))
    start = _info(env)
    assert ("table", "drawer_link") in start["blocks"]["pink_block"]["contacts"]
    _hold(env, "pink", (x, y, z + 0.07))
    assert ORACLE.get_task_info(start, _info(env)) == {"lift_pink_block_drawer"}


def test_place_needs_a_held_block_released_onto_the_named_link(scene):
    env = scene
    red = _red(env)
    _hold(env, "red", red + [0, 0, 0.1])
    start = _info(env)
    _release(env)
    x, y = S.SLIDER_SPOTS["slider_right"]
    _put(env, "red", (x, y, ST.SLIDER_Z - 0.0015))
    assert ORACLE.get_task_info(start, _info(env)) == {"place_in_slider"}
    x, y, z = ST.drawer_spots(0.22)[1]
    _put(env, "red", (x, y, z - 0.0015))
    assert ORACLE.get_task_info(start, _info(env)) == {"place_in_drawer"}
    _hold(env, "red", (x, y, z - 0.0015))  # still in the hand: not placed
    assert not ORACLE.get_task_info(start, _info(env)) & {"place_in_slider", "place_in_drawer"}
    _release(env)
    _put(env, "red", red)  # set back on the table: neither place task
    assert ORACLE.get_task_info(start, _info(env)) == set()


def test_stack_and_unstack_need_block_only_contacts_and_a_still_block(scene):
    env = scene
    start = _info(env)
    blue = np.array(p.getBasePositionAndOrientation(env.blocks["blue"], physicsClientId=env.cid)[0])
    on_top = blue + [0, 0, 2 * ST.BLOCK_HALF - 0.0005]
    _put(env, "red", on_top)
    stacked = _info(env)
    assert ORACLE.get_task_info(start, stacked) >= {"stack_block"}
    assert "unstack_block" not in ORACLE.get_task_info(start, stacked)
    _put(env, "red", on_top, vel=(1.5, 0, 0))  # still moving fast: not a stack
    assert "stack_block" not in ORACLE.get_task_info(start, _info(env))
    _put(env, "red", on_top)
    stacked = _info(env)
    _hold(env, "red", on_top + [0, 0, 0.05])
    assert "unstack_block" in ORACLE.get_task_info(stacked, _info(env))
    _release(env)
    _put(env, "red", on_top + [0.001, 0, 0])  # still on the other block
    assert "unstack_block" not in ORACLE.get_task_info(stacked, _info(env))


def test_lights_follow_switch_level_and_button_rising_edge(scene):
    env = scene
    start = _info(env)
    p.resetJointState(env.table, env.joint_idx["base__switch"], 0.07, physicsClientId=env.cid)
    p.resetJointState(env.table, env.joint_idx["base__button"], 0.02, physicsClientId=env.cid)
    assert ORACLE.get_task_info(start, _info(env)) == {"turn_on_lightbulb", "turn_on_led"}
    on = _info(env)
    p.resetJointState(env.table, env.joint_idx["base__switch"], 0.03, physicsClientId=env.cid)
    assert ORACLE.get_task_info(on, _info(env)) == {"turn_off_lightbulb"}  # button still down: no edge


def test_push_into_drawer_needs_table_start_drawer_end_and_no_robot_contact(scene):
    env = scene
    start = _info(env)
    red = _red(env)
    x, y, z = ST.drawer_spots(0.22)[2]
    _put(env, "red", (x, y, z - 0.0015))
    assert ORACLE.get_task_info(start, _info(env)) == {"push_into_drawer"}
    _hold(env, "red", (x, y, z - 0.0015))  # the robot still touches it
    assert ORACLE.get_task_info(start, _info(env)) == set()
    _release(env)
    # a block that started on the cabinet floor does not count
    _put(env, "red", red)
    pink_in_drawer = ST.drawer_spots(0.22)[0]
    _put(env, "pink", (pink_in_drawer[0], pink_in_drawer[1], pink_in_drawer[2] - 0.0015))
    assert ORACLE.get_task_info(start, _info(env)) == set()
