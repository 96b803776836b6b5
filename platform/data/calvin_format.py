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
from .errors import load_npy, load_pickled_npy

# A column whose std is at most this fraction of max(|mean|, 1) is constant: float64 sums of a
# constant float32 column leave a std of ~1e-8 * |mean| (cancellation), not 0, and dividing by
# that would blow an off-by-a-little value at evaluation up by 1e8.
CONSTANT_STD_RELATIVE = 1e-6


def usable_std(mean: list[float], std: list[float]) -> list[float]:
    """The std each robot_obs/scene_obs column is divided by: its own, or 1.0 for a constant
    column (centred, not scaled); the one rule the writer writes and the reader applies."""
    return [1.0 if s <= CONSTANT_STD_RELATIVE * max(abs(m), 1.0) else float(s)
            for m, s in zip(mean, std, strict=True)]


def parse_statistics(path: Path) -> dict:
    """statistics.yaml -> plain lists, stds >= 0 with a constant column's std read as 1.0
    (usable_std); accepts act_*_bound and action_*_bound spellings."""
    if not path.is_file():
        raise FileNotFoundError(f"CALVIN statistics file not found: {path}")
    try:
        with open(path) as f:
            data = yaml.safe_load(f) or {}
    except yaml.YAMLError as err:
        raise CalvinFormatError(f"{path}: not valid YAML ({err})") from err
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
        if len(out[key]["mean"]) != len(out[key]["std"]):
            raise CalvinFormatError(f"{path}: key {key!r} has {len(out[key]['mean'])} means and "
                                    f"{len(out[key]['std'])} stds")
    for lo, hi in (("act_min_bound", "act_max_bound"), ("action_min_bound", "action_max_bound")):
        if lo in data and hi in data:
            out["act_min_bound"] = [float(x) for x in data[lo]]
            out["act_max_bound"] = [float(x) for x in data[hi]]
            break
    else:
        raise CalvinFormatError(
            f"{path}: missing keys 'act_min_bound'/'act_max_bound' (or 'action_min_bound'/'action_max_bound')"
        )
    vectors = [(f"{k}.{part}", out[k][part]) for k in ("robot_obs", "scene_obs") if k in out
               for part in ("mean", "std")]
    for key, values in (*vectors, ("act_min_bound", out["act_min_bound"]),
                        ("act_max_bound", out["act_max_bound"])):
        if not all(np.isfinite(values)) or (key.endswith("std") and min(values, default=0.0) < 0):
            raise CalvinFormatError(f"{path}: key {key!r} must hold finite numbers"
                                    f"{' >= 0' if key.endswith('std') else ''}, got {values}")
    for key in ("robot_obs", "scene_obs"):
        if key in out:  # a constant column (std 0) is centred only: see usable_std
            out[key]["std"] = usable_std(out[key]["mean"], out[key]["std"])
    return out


def load_segments(path: Path) -> np.ndarray:
    """ep_start_end_ids.npy -> (N, 2) int64 inclusive [start, end] rows, sorted by start."""
    if not path.is_file():
        raise FileNotFoundError(f"CALVIN segment file not found: {path}")
    expected = "an (N, 2) int array of inclusive [start, end] frame ids"
    raw = load_npy(path, expected)
    if raw.dtype.kind not in "iu" or raw.size % 2:
        raise CalvinFormatError(f"{path}: holds a {raw.dtype} array of shape {raw.shape}; expected {expected}")
    segs = np.asarray(raw, dtype=np.int64).reshape(-1, 2)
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
    """auto_lang_ann.npy -> its dict, checked for `language.ann`, `language.task`, `info.indx`."""
    if not path.is_file():
        raise FileNotFoundError(f"CALVIN language annotation file not found: {path}")
    ann = load_pickled_npy(path, "a pickled dict with keys language.ann, language.task, info.indx")
    if not isinstance(ann, dict):
        raise CalvinFormatError(f"{path}: expected a pickled dict")
    for outer, inner in (("language", "ann"), ("language", "task"), ("info", "indx")):
        if outer not in ann or not isinstance(ann[outer], dict) or inner not in ann[outer]:
            raise CalvinFormatError(f"{path}: missing key '{outer}.{inner}'")
    indx = ann["info"]["indx"]
    if any(np.shape(pair) != (2,) for pair in indx):
        raise CalvinFormatError(f"{path}: key 'info.indx' must hold (start, end) pairs")
    return ann


def load_scene_info(path: Path) -> dict[str, tuple[int, int]]:
    """scene_info.npy -> {scene: (first, last)}; {} when the file is absent (it is optional)."""
    if not path.is_file():
        return {}  # optional (validation folders of the official splits lack it)
    info = load_pickled_npy(path, "a pickled dict {scene: [first, last]}")
    if not isinstance(info, dict) or any(np.shape(v) != (2,) for v in info.values()):
        raise CalvinFormatError(f"{path}: expected a pickled dict {{scene: [first, last]}}")
    return {str(k): (int(v[0]), int(v[1])) for k, v in info.items()}

