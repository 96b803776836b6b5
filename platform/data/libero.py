"""Reader of official LIBERO HDF5 demonstration files, with the paper's sparse language split.

Format (docs/libero.md, "Official HDF5 demo layout"; LIBERO's `dataset_utils.get_dataset_info`): one file per task;
`data.attrs["problem_info"]` is JSON with `language_instruction`; `data/demo_<i>/actions`
(T, 7) and `data/demo_<i>/obs/<key>` with images `agentview_rgb`, `eye_in_hand_rgb` (uint8,
stored upside down, OpenGL origin) and proprio `ee_pos` (3), `ee_ori` (3) (or `ee_states`
(6)), `gripper_states` (2), `joint_states` (7). Demos are ordered by the integer after `demo_`.
When `problem_info` lacks the instruction, it is read from the task's BDDL problem
(`data.attrs["bddl_file_content"]`, `(:language ...)`).

Paper, App. LIBERO: "one set consists of single demonstrations accompanied by language
annotations, and the other comprises 49 demonstrations without labels"; "for generating goal
images, we utilized the final state of each rollout". So, per task, ceil(lang_fraction * n)
demos (at least one when lang_fraction > 0; 1 of 50 at the default 2 %) keep the task's
instruction, chosen by a seeded permutation; every demo is a goal-image demo whose goal is
its final frame (`goal_mode="final"`; "geometric" uses the CALVIN goal sampler instead).

Windows follow the CALVIN reader (platform/data/calvin.py): a window at frame t has the
actions t .. t+T-1 of its demo, the MGF target min(t+v, last) and the goal frame. Frame ids are
global (demos concatenated); a labelled demo is one "annotation" covering the whole demo, so
PlayBatchSampler draws from this dataset unchanged.

`action_free=True` reads no actions (the files may have none, e.g. video): ACTIONS is zeros
and the policy must train without the score-matching loss (MDTConfig.action_free).

Images are flipped upright and proprio/actions converted to the platform's conventions
(robot_obs layout of platform.envs.libero; gripper -1 close / +1 open), matching LiberoEnv.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import warnings
from pathlib import Path

import numpy as np

from platform.config.libero import LiberoDataConfig

from .cache import check_finite
from .episodic import EpisodicFrames, flush_memmaps
from .errors import DatasetError

__all__ = ["LiberoDataConfig", "LiberoDataset", "LiberoFormatError", "language_from_bddl",
           "sparse_label_split"]

_DEMO = re.compile(r"^demo_(\d+)$")


class LiberoFormatError(DatasetError):
    """A LIBERO HDF5 file that does not have the official layout (names the file and key)."""


def language_from_bddl(text: str) -> str:
    """The `(:language ...)` instruction of a BDDL problem, lower-cased as LIBERO does."""
    m = re.search(r"\(:language\s+([^)]*)\)", text)
    if not m:
        raise LiberoFormatError("BDDL problem has no (:language ...) entry")
    return " ".join(m.group(1).split()).strip().lower()


def task_name(path: Path) -> str:
    """LIBERO's name of the task a demo file holds: the file name without `_demo.hdf5`."""
    return path.stem.removesuffix("_demo")


def sparse_label_split(n_demos: int, fraction: float, seed: int, task: str | int) -> np.ndarray:
    """(n_demos,) bool: which demos of one task keep their language label.

    ceil(fraction * n) demos (at least one when fraction > 0), picked by a permutation seeded
    with (seed, the task's name), so the split is fixed per task and independent of which
    other files lie beside it and how they sort. An int `task` (a reader's own task index)
    seeds with that number instead.
    """
    if n_demos == 0 or fraction <= 0.0:
        return np.zeros(n_demos, dtype=bool)
    k = min(n_demos, max(1, math.ceil(fraction * n_demos - 1e-9)))
    key = task if isinstance(task, int) else int.from_bytes(hashlib.sha256(task.encode()).digest()[:8], "little")
    chosen = np.random.default_rng([seed, key, 7]).permutation(n_demos)[:k]
    out = np.zeros(n_demos, dtype=bool)
    out[chosen] = True
    return out


def _task_files(cfg: LiberoDataConfig) -> list[Path]:
    root = Path(cfg.path)
    if root.is_file():
        return [root]
    if not root.is_dir():
        raise FileNotFoundError(f"LIBERO data path not found: {root}")
    files = sorted(p for p in root.rglob(cfg.pattern) if p.is_file() and ".cache" not in p.parts[-2])
    if not files:
        raise FileNotFoundError(f"no LIBERO files matching {cfg.pattern!r} under {root}")
    return files


def _read_task(path: Path, cfg: LiberoDataConfig) -> tuple[str, list]:
    """(instruction, [h5py demo groups sorted by index]) of one task file; the file stays open."""
    import h5py

    try:
        f = h5py.File(path, "r")
    except OSError as err:
        raise LiberoFormatError(f"{path}: not a readable HDF5 file ({err})") from err
    if "data" not in f:
        raise LiberoFormatError(f"{path}: missing group 'data'")
    data = f["data"]
    lang = ""
    if "problem_info" in data.attrs:
        try:
            lang = json.loads(data.attrs["problem_info"]).get("language_instruction", "")
        except (TypeError, json.JSONDecodeError) as err:
            raise LiberoFormatError(f"{path}: data.attrs['problem_info'] is not JSON ({err})") from err
    if not lang and "bddl_file_content" in data.attrs:
        lang = language_from_bddl(str(data.attrs["bddl_file_content"]))
    if not lang:
        raise LiberoFormatError(
            f"{path}: no language instruction (data.attrs problem_info.language_instruction or "
            "bddl_file_content)"
        )
    names = [(int(m.group(1)), n) for n in data if (m := _DEMO.match(n))]
    if not names:
        raise LiberoFormatError(f"{path}: no 'data/demo_<i>' groups")
    demos = [data[n] for _, n in sorted(names)]
    if cfg.num_demos:
        demos = demos[: cfg.num_demos]
    return " ".join(str(lang).split()), demos


def _need(group, key: str, path: Path):
    if key not in group:
        raise LiberoFormatError(f"{path}: missing key '{group.name}/{key}'")
    return group[key]


def _demo_arrays(demo, path: Path, cfg: LiberoDataConfig) -> dict[str, np.ndarray]:
    """One demo's arrays in the platform's layout and conventions."""
    obs = _need(demo, "obs", path)
    static = np.asarray(_need(obs, cfg.static_key, path))
    gripper = np.asarray(_need(obs, cfg.gripper_key, path))
    n = len(static)
    if "ee_pos" in obs and "ee_ori" in obs:
        ee = [np.asarray(obs["ee_pos"]), np.asarray(obs["ee_ori"])]
    else:
        ee = [np.asarray(_need(obs, "ee_states", path))]
    parts = ee + [np.asarray(_need(obs, "gripper_states", path)),
                  np.asarray(_need(obs, "joint_states", path))]
    try:
        robot = np.concatenate([p.reshape(n, -1) for p in parts], axis=1).astype(np.float32)
    except ValueError as err:
        raise LiberoFormatError(f"{path}: {demo.name}/obs proprio keys differ in length from "
                                f"{cfg.static_key} ({n} frames): {err}") from err
    check_finite(robot, f"{path}: {demo.name}/obs", "ee_pos/ee_ori/gripper_states/joint_states")
    if robot.shape[1] != 15:
        raise LiberoFormatError(f"{path}: {demo.name}/obs proprio has {robot.shape[1]} dims, expected "
                                "15 (ee_pos 3, ee_ori 3, gripper_states 2, joint_states 7)")
    if cfg.action_free:
        actions = np.zeros((n, 7), dtype=np.float32)
    else:
        actions = np.asarray(_need(demo, "actions", path), dtype=np.float32)
        if actions.ndim != 2 or actions.shape[1] != 7:
            raise LiberoFormatError(f"{path}: {demo.name}/actions has shape {actions.shape}, expected (T, 7)")
        check_finite(actions, f"{path}: {demo.name}", "actions")
        actions = actions.copy()
        actions[:, 6] = -actions[:, 6]  # LIBERO +1 close -> platform -1 close
    for key, arr in ((cfg.static_key, static), (cfg.gripper_key, gripper), ("actions", actions)):
        if len(arr) != n:
            raise LiberoFormatError(f"{path}: {demo.name}: {key} has {len(arr)} frames, obs has {n}")
        if key != "actions" and (arr.ndim != 4 or arr.shape[-1] != 3 or arr.dtype != np.uint8):
            raise LiberoFormatError(f"{path}: {demo.name}/obs/{key} must be uint8 (T, H, W, 3), "
                                    f"got {arr.dtype} {arr.shape}")
    if cfg.flip_images:
        static, gripper = static[:, ::-1], gripper[:, ::-1]
    return {"rgb_static": np.ascontiguousarray(static), "rgb_gripper": np.ascontiguousarray(gripper),
            "robot_obs": robot, "actions": actions}


class LiberoDataset(EpisodicFrames):
    """Windows of LIBERO demonstrations as Sample dicts (keys.py), duck-compatible with
    CalvinDataset for PlayBatchSampler (`len_vis`, `vis_start`, `len_lang`, `lang_start`,
    `lang_last_start`, `sample_batch`, `statistics`)."""

    _cache_keys = ("rgb_static", "rgb_gripper", "robot_obs", "actions")  # all of a demo's arrays
    _segment_word = "demo"
    _lang_outside = "window starts lie outside their labelled demo"

    def __init__(self, cfg: LiberoDataConfig) -> None:
        if not cfg.path:
            raise ValueError("LiberoDataConfig.path is empty: set data.libero.path to the demo files")
        self.cfg = cfg
        self.files = _task_files(cfg)
        self.task_lang: list[str] = []
        self.task_file: list[str] = []
        demo_task, demo_len, demo_name = [], [], []
        handles = []
        for path in self.files:
            lang, demos = _read_task(path, cfg)
            self.task_lang.append(lang)
            self.task_file.append(str(path))
            handles.append((path, demos))
            for d in demos:
                obs = _need(d, "obs", path)
                demo_len.append(len(_need(obs, cfg.static_key, path)))
                demo_task.append(len(self.task_lang) - 1)
                demo_name.append(f"{path.name}:{d.name.split('/')[-1]}")
        self.demo_task = np.asarray(demo_task, dtype=np.int64)
        self.demo_len, self.demo_start, self.demo_end = self._segments(demo_len)  # demo_end inclusive
        self.demo_name = demo_name
        self.demo_labelled = np.zeros(len(demo_len), dtype=bool)
        for t, path in enumerate(self.files):
            rows = np.flatnonzero(self.demo_task == t)
            self.demo_labelled[rows] = sparse_label_split(len(rows), cfg.lang_fraction, cfg.split_seed,
                                                          task_name(path))
        self._arrays = self._load(handles)
        for _, demos in handles:
            demos[0].file.close()
        T = cfg.action_chunk
        n_win = np.maximum(0, self.demo_len - T + 1)
        self._index_windows(self.demo_start, n_win)
        lab = np.flatnonzero(self.demo_labelled & (n_win > 0))
        labelled_task = np.zeros(len(self.files), dtype=bool)
        labelled_task[self.demo_task[self.demo_labelled]] = True
        windowed_task = np.zeros(len(self.files), dtype=bool)
        windowed_task[self.demo_task[lab]] = True
        silent = np.flatnonzero(labelled_task & ~windowed_task)  # labels that give no window
        for t in silent:  # one warning per task, whatever train.batch_lang is
            rows = np.flatnonzero(self.demo_labelled & (self.demo_task == t))
            demos = ", ".join(f"data/{self.demo_name[i].split(':')[-1]} ({self.demo_len[i]} frames)"
                              for i in rows)
            warnings.warn(f"{self.files[t]}: task {task_name(self.files[t])!r} has no language window: "
                          f"its labelled demo(s) {demos} are shorter than the window "
                          f"(action_chunk={T} frames; data.libero.lang_fraction={cfg.lang_fraction})",
                          stacklevel=2)
        if len(silent):
            t = int(silent[0])
            short = [self.demo_name[i].split(":")[-1]
                     for i in np.flatnonzero(self.demo_labelled & (self.demo_task == t))]
            self.lang_problem = (
                f"{self.files[t]}: the labelled demo(s) data/{', data/'.join(short)} of task "
                f"{task_name(self.files[t])!r} are shorter than action_chunk={T} frames, so the "
                f"task has no language window ({len(silent)} of {len(self.files)} tasks like it; "
                f"data.libero.lang_fraction={cfg.lang_fraction} labels too few demos)")
        self.lang_demo = lab
        self.lang_text = [self.task_lang[self.demo_task[i]] for i in lab]
        self.lang_start = self.demo_start[lab]
        self.lang_last_start = self.demo_end[lab] - T + 1
        self._stats = self._compute_stats()

    # ---- storage -----------------------------------------------------------------------------
    def _fingerprint(self) -> dict:
        """What the cache is built from: the files (path, size, mtime) and the reading options."""
        c = self.cfg
        return {"files": [[str(p), p.stat().st_size, p.stat().st_mtime_ns] for p in self.files],
                "num_demos": c.num_demos, "action_free": c.action_free, "flip": c.flip_images,
                "keys": [c.static_key, c.gripper_key], "version": 2}

    def _load(self, handles: list) -> dict[str, np.ndarray]:
        """All frames concatenated: from the memmap cache (built once) or into RAM."""
        cfg = self.cfg
        self._cache_path: Path | None = None
        if not cfg.use_cache:
            parts = [(p, d, _demo_arrays(d, p, cfg)) for p, demos in handles for d in demos]
            first = parts[0][2]
            for p, d, arr in parts:  # the cache build checks the same (_write_cache)
                for k, v in arr.items():
                    if v.shape[1:] != first[k].shape[1:]:
                        raise LiberoFormatError(f"{p}: {d.name}: {k} frames are {v.shape[1:]}, "
                                                f"other demos {first[k].shape[1:]}")
            return {k: np.concatenate([x[k] for _, _, x in parts]) for k in first}
        root = Path(cfg.path)
        base = Path(cfg.cache_dir) if cfg.cache_dir else (root if root.is_dir() else root.parent) / ".cache_libero"
        return self._build_and_open(base, self._fingerprint(), lambda tmp: self._write_cache(tmp, handles))

    def _write_cache(self, tmp: Path, handles: list) -> dict[str, list[int]]:
        """Write the concatenated arrays as .npy memory maps into `tmp`; returns their shapes."""
        total = int(self.demo_len.sum())
        out = None
        row = 0
        for p, demos in handles:
            for d in demos:
                arr = _demo_arrays(d, p, self.cfg)
                if out is None:
                    out = {k: np.lib.format.open_memmap(tmp / f"{k}.npy", mode="w+", dtype=v.dtype,
                                                        shape=(total, *v.shape[1:]))
                           for k, v in arr.items()}
                n = len(arr["actions"])
                for k, v in arr.items():
                    if v.shape[1:] != out[k].shape[1:]:
                        raise LiberoFormatError(f"{p}: {d.name}: {k} frames are {v.shape[1:]}, "
                                                f"other demos {out[k].shape[1:]}")
                    out[k][row : row + n] = v
                row += n
        return flush_memmaps(out)

    def _vectors(self) -> tuple[np.ndarray, np.ndarray]:
        """(robot_obs, actions): stored beside the frames (the cache or RAM)."""
        return self._arrays["robot_obs"], self._arrays["actions"]

    # ---- index (len_vis, vis_start, len_lang: WindowIndex; a labelled demo is one annotation)
    def demo_of(self, frame_ids: np.ndarray | int) -> np.ndarray:
        """Demo row of each global frame id."""
        return self._segment_of(frame_ids)

    def __repr__(self) -> str:
        return (f"LiberoDataset({self.cfg.path}, tasks={len(self.task_lang)}, demos={len(self.demo_len)}, "
                f"labelled={int(self.demo_labelled.sum())}, frames={self.num_frames}, "
                f"action_free={self.cfg.action_free})")
