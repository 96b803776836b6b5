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
from pathlib import Path

import numpy as np

from platform.config.libero import LiberoDataConfig

from . import keys as K
from .cache import build_cache_once, check_finite
from .errors import DatasetError
from .goal_sampling import goal_frames, goal_offsets
from .windows import WindowIndex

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


def _open_cache(cache: Path) -> dict[str, np.ndarray]:
    """The cache's arrays as read-only memory maps."""
    return {k: np.load(cache / f"{k}.npy", mmap_mode="r")
            for k in ("rgb_static", "rgb_gripper", "robot_obs", "actions")}


class LiberoDataset(WindowIndex):
    """Windows of LIBERO demonstrations as Sample dicts (keys.py), duck-compatible with
    CalvinDataset for PlayBatchSampler (`len_vis`, `vis_start`, `len_lang`, `lang_start`,
    `lang_last_start`, `sample_batch`, `statistics`)."""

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
        self.demo_len = np.asarray(demo_len, dtype=np.int64)
        self.demo_name = demo_name
        self.demo_start = np.concatenate([[0], np.cumsum(self.demo_len)[:-1]]).astype(np.int64)
        self.demo_end = self.demo_start + self.demo_len - 1  # inclusive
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
        fingerprint = self._fingerprint()
        name = hashlib.sha1(json.dumps(fingerprint, sort_keys=True).encode()).hexdigest()[:12]
        self._cache_path = build_cache_once(base / name, fingerprint, lambda tmp: self._write_cache(tmp, handles))
        return _open_cache(self._cache_path)

    def __getstate__(self) -> dict:
        """Pickle without the memory maps (DataLoader workers reopen them)."""
        state = dict(self.__dict__)
        if state.get("_cache_path") is not None:
            state["_arrays"] = None
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        if self._arrays is None:
            self._arrays = _open_cache(self._cache_path)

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
        shapes = {k: list(v.shape) for k, v in out.items()}
        for v in out.values():
            v.flush()
        del out
        return shapes

    def _compute_stats(self) -> dict:
        robot = np.asarray(self._arrays["robot_obs"], dtype=np.float64)
        act = np.asarray(self._arrays["actions"])
        return {"robot_obs": {"mean": robot.mean(0).tolist(), "std": robot.std(0).tolist()},
                "act_min_bound": act.min(0).tolist(), "act_max_bound": act.max(0).tolist()}

    # ---- index (len_vis, vis_start, len_lang: WindowIndex; a labelled demo is one annotation)
    @property
    def num_frames(self) -> int:
        """Total frames over all demos."""
        return int(self.demo_len.sum())

    def demo_of(self, frame_ids: np.ndarray | int) -> np.ndarray:
        """Demo row of each global frame id."""
        f = np.asarray(frame_ids, dtype=np.int64)
        if np.any((f < 0) | (f >= self.num_frames)):
            raise KeyError(f"frame ids outside [0, {self.num_frames})")
        return np.searchsorted(self.demo_start, f, side="right") - 1

    def statistics(self) -> dict:
        """{"robot_obs": {"mean", "std"}, "act_min_bound", "act_max_bound"} over all frames."""
        return json.loads(json.dumps(self._stats))

    # ---- samples -----------------------------------------------------------------------------
    def sample_batch(self, frame_ids: np.ndarray, rng: np.random.Generator,
                     lang_indices: np.ndarray | None = None) -> dict:
        """Stacked Samples for windows starting at global `frame_ids` (see module docstring)."""
        cfg, T = self.cfg, self.cfg.action_chunk
        t = np.asarray(frame_ids, dtype=np.int64).ravel()
        demo = self.demo_of(t)
        end = self.demo_end[demo]
        if np.any(t + T - 1 > end):
            raise ValueError(f"windows starting at {t[t + T - 1 > end][:5].tolist()} leave their demo "
                             f"before {T} actions")
        if lang_indices is not None:
            li = np.asarray(lang_indices, dtype=np.int64).ravel()
            if li.shape != t.shape or np.any((li < 0) | (li >= self.len_lang)):
                raise IndexError(f"lang_indices must be {t.shape[0]} ints in [0, {self.len_lang})")
            if np.any(self.lang_demo[li] != demo):
                raise ValueError("window starts lie outside their labelled demo")
        if cfg.goal_mode == "final":
            goal = end
        else:
            offsets = goal_offsets(rng, len(t), mode=cfg.goal_offset_mode, p=cfg.goal_p,
                                   low=cfg.goal_min, high=cfg.goal_max, action_chunk=T)
            goal = goal_frames(t, offsets, end)
        future = np.minimum(t + cfg.foresight, end)
        B = len(t)
        a = self._arrays
        static = a["rgb_static"][np.concatenate([t, goal, future])]
        gripper = a["rgb_gripper"][np.concatenate([t, future])]
        out = {
            K.RGB_STATIC: static[:B], K.RGB_GRIPPER: gripper[:B],
            K.ROBOT_OBS: np.asarray(a["robot_obs"][t]),
            K.ACTIONS: np.asarray(a["actions"][t[:, None] + np.arange(T)]),
            K.GOAL_RGB_STATIC: static[B : 2 * B], K.FUTURE_RGB_STATIC: static[2 * B :],
            K.FUTURE_RGB_GRIPPER: gripper[B:], K.FRAME_ID: t.copy(), K.GOAL_FRAME_ID: goal.copy(),
        }
        if lang_indices is None:
            out[K.LANG_TEXT] = [""] * B
            out[K.HAS_LANG] = np.zeros(B, dtype=bool)
        else:
            out[K.LANG_TEXT] = [self.lang_text[i] for i in li]
            out[K.HAS_LANG] = np.ones(B, dtype=bool)
        return out

    def read_frames(self, key: str, frame_ids: np.ndarray) -> np.ndarray:
        """Stored values of `key` (e.g. a camera) at global `frame_ids`: what frozen caches encode."""
        return np.asarray(self._arrays[key][np.asarray(frame_ids, dtype=np.int64)])

    def sample(self, frame_id: int, rng: np.random.Generator, lang_index: int | None = None) -> dict:
        """One Sample dict for the window starting at global `frame_id`."""
        lang = None if lang_index is None else np.array([lang_index])
        batch = self.sample_batch(np.array([frame_id]), rng, lang)
        out = {k: batch[k][0] for k in K.ALL}
        out[K.FRAME_ID] = int(out[K.FRAME_ID])
        out[K.HAS_LANG] = bool(out[K.HAS_LANG])
        out[K.LANG_TEXT] = str(out[K.LANG_TEXT])
        return out

    def __repr__(self) -> str:
        return (f"LiberoDataset({self.cfg.path}, tasks={len(self.task_lang)}, demos={len(self.demo_len)}, "
                f"labelled={int(self.demo_labelled.sum())}, frames={self.num_frames}, "
                f"action_free={self.cfg.action_free})")
