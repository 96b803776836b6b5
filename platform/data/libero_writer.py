"""Writer for LIBERO's official HDF5 layout: one file per task, `data/demo_<i>/obs/...`.

The reader is platform/data/libero.py. The writer takes plain values (arrays, strings, the
env's keyword arguments), so any recorder can use it without the simulator.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

# optional: state-only demos have no images
IMAGE_KEYS = ("agentview_rgb", "eye_in_hand_rgb")
TOP_KEYS = ("actions", "states", "robot_states", "rewards", "dones")


@dataclass
class LiberoTaskInfo:
    """What a task file stores about its task besides the demos (problem_name is the BDDL
    problem's, also env_args' env_name; scripted_expert names the recording module)."""

    problem_name: str
    domain_name: str
    language_instruction: str
    # the env's constructor arguments; bddl_file_name among them is dropped from env_args
    # because the file stores it (and the BDDL text) as attributes of its own
    env_kwargs: Mapping[str, Any]
    bddl_file_name: str
    bddl_file_content: str
    scripted_expert: str


@dataclass
class LiberoDemo:
    """One recorded episode: per-step arrays by key (IMAGE_KEYS optional, gripper_states,
    joint_states, ee_states (T, 6) position + axis-angle, TOP_KEYS) and its initial state."""

    arrays: Mapping[str, np.ndarray]
    init_index: int
    init_state: np.ndarray


def write_demo_file(path: Path, info: LiberoTaskInfo, demos: Sequence[LiberoDemo]) -> None:
    """Write one task's demos as an official-layout LIBERO HDF5 file, atomically."""
    import h5py

    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        with h5py.File(tmp, "w") as f:
            data = f.create_group("data")
            problem = {"problem_name": info.problem_name, "domain_name": info.domain_name,
                       "language_instruction": info.language_instruction}
            data.attrs["problem_info"] = json.dumps(problem)
            data.attrs["env_args"] = json.dumps({
                "type": 1, "env_name": problem["problem_name"],
                "env_kwargs": {k: v for k, v in info.env_kwargs.items() if k != "bddl_file_name"},
            })
            data.attrs["bddl_file_name"] = info.bddl_file_name
            data.attrs["bddl_file_content"] = info.bddl_file_content
            data.attrs["macros_image_convention"] = "opengl"  # images stored upside down
            data.attrs["scripted_expert"] = info.scripted_expert
            total = 0
            for i, demo in enumerate(demos):
                a = demo.arrays
                g = data.create_group(f"demo_{i}")
                obs = g.create_group("obs")
                for key in IMAGE_KEYS:
                    if key in a:
                        obs.create_dataset(key, data=a[key].astype(np.uint8), compression="gzip",
                                           compression_opts=4)
                obs.create_dataset("gripper_states", data=a["gripper_states"])
                obs.create_dataset("joint_states", data=a["joint_states"])
                obs.create_dataset("ee_states", data=a["ee_states"])
                obs.create_dataset("ee_pos", data=a["ee_states"][:, :3])
                obs.create_dataset("ee_ori", data=a["ee_states"][:, 3:])
                for key in TOP_KEYS:
                    g.create_dataset(key, data=a[key])
                g.attrs["num_samples"] = len(a["actions"])
                g.attrs["init_index"] = demo.init_index
                g.attrs["init_state"] = demo.init_state
                total += len(a["actions"])
            data.attrs["num_demos"] = len(demos)
            data.attrs["total"] = total
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
