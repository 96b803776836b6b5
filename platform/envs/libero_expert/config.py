"""Gains, clearances and timing of the scripted LIBERO pick-and-place (grasp choice and control)."""

from __future__ import annotations

from dataclasses import dataclass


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
