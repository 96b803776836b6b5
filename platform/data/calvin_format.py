"""Parsers of the CALVIN split's metadata files, with errors naming the file and the key:
ep_start_end_ids.npy, the per-frame file names, auto_lang_ann.npy, scene_info.npy and
statistics.yaml (docs/calvin.md, "Dataset layout" to "Language annotations")."""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
import yaml

from .cache import CalvinFormatError


def parse_statistics(path: Path) -> dict:
    """statistics.yaml -> plain lists; accepts act_*_bound and action_*_bound spellings."""
    if not path.is_file():
        raise FileNotFoundError(f"CALVIN statistics file not found: {path}")
    with open(path) as f:
        data = yaml.safe_load(f) or {}
    if not isinstance(data, dict):
        raise CalvinFormatError(f"{path}: expected a mapping at top level")
    out: dict = {}
    for key in ("robot_obs", "scene_obs"):
        if key not in data:
            if key == "robot_obs":
                raise CalvinFormatError(f"{path}: missing key 'robot_obs'")
            continue
        entries = data[key] if isinstance(data[key], list) else [data[key]]
        norm = next(
            (e for e in entries if isinstance(e, dict) and "mean" in e and "std" in e), None
        )
        if norm is None:
            raise CalvinFormatError(f"{path}: key {key!r} has no entry with 'mean' and 'std'")
        out[key] = {
            "mean": [float(x) for x in norm["mean"]],
            "std": [float(x) for x in norm["std"]],
        }
    for lo, hi in (("act_min_bound", "act_max_bound"), ("action_min_bound", "action_max_bound")):
        if lo in data and hi in data:
            out["act_min_bound"] = [float(x) for x in data[lo]]
            out["act_max_bound"] = [float(x) for x in data[hi]]
            break
    else:
        raise CalvinFormatError(
            f"{path}: missing keys 'act_min_bound'/'act_max_bound' (or 'action_min_bound'/'action_max_bound')"
        )
    return out


def load_segments(path: Path) -> np.ndarray:
    if not path.is_file():
        raise FileNotFoundError(f"CALVIN segment file not found: {path}")
    segs = np.asarray(np.load(path), dtype=np.int64).reshape(-1, 2)
    if len(segs) == 0:
        raise CalvinFormatError(f"{path}: no segments")
    segs = segs[np.argsort(segs[:, 0], kind="stable")]
    if np.any(segs[:, 1] < segs[:, 0]) or np.any(segs[1:, 0] <= segs[:-1, 1]):
        raise CalvinFormatError(
            f"{path}: segments must be inclusive [start, end] and must not overlap"
        )
    return segs


def naming_pattern(split_dir: Path) -> tuple[str, int]:
    """(prefix, n_digits) of the per-frame files, from the first `<prefix><digits>.npz` seen."""
    pattern = re.compile(r"^(\D*)(\d+)\.npz$")
    with os.scandir(split_dir) as it:
        for entry in it:
            m = pattern.match(entry.name)
            if m:
                return m.group(1), len(m.group(2))
    raise FileNotFoundError(f"no per-frame files like episode_0000000.npz in {split_dir}")


def load_lang_file(path: Path) -> dict:
    if not path.is_file():
        raise FileNotFoundError(f"CALVIN language annotation file not found: {path}")
    ann = np.load(path, allow_pickle=True)
    ann = (
        ann.item()
        if isinstance(ann, np.ndarray) and ann.dtype == object and ann.shape == ()
        else ann
    )
    if not isinstance(ann, dict):
        raise CalvinFormatError(f"{path}: expected a pickled dict")
    for outer, inner in (("language", "ann"), ("language", "task"), ("info", "indx")):
        if outer not in ann or inner not in ann[outer]:
            raise CalvinFormatError(f"{path}: missing key '{outer}.{inner}'")
    return ann


def load_scene_info(path: Path) -> dict[str, tuple[int, int]]:
    if not path.is_file():
        return {}  # optional (validation folders of the official splits lack it)
    info = np.load(path, allow_pickle=True)
    info = info.item() if isinstance(info, np.ndarray) and info.shape == () else info
    if not isinstance(info, dict):
        raise CalvinFormatError(f"{path}: expected a pickled dict {{scene: [first, last]}}")
    return {str(k): (int(v[0]), int(v[1])) for k, v in info.items()}

