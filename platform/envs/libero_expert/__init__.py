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

from platform.envs.libero import robot_obs_from_raw
from platform.envs.libero_expert.config import ExpertConfig
from platform.envs.libero_expert.controller import PickPlaceExpert, SequenceExpert
from platform.envs.libero_expert.recorder import generate, run_episode, write_task_file

# robot_obs_from_raw is re-exported for writers that build the platform layout from raw obs
__all__ = ["ExpertConfig", "PickPlaceExpert", "SequenceExpert", "run_episode", "write_task_file",
           "generate", "robot_obs_from_raw"]
