"""Reader of local LeRobot datasets (v3.0, v2.1) as MDT training windows (the Sample contract).

Format: platform/data/lerobot_format.py (metadata and frame tables, pyarrow) and
platform/data/lerobot_video.py (frames, PyAV); mapping, labels, goals: docs/lerobot.md,
"Mapping to MDT's inputs", "Sparse language labels", "Goals and MGF targets".

Frame ids are global over the selected episodes in ascending episode index, each episode's
frames in frame_index order. Camera frames are decoded once into a memory-mapped cache
(`build_cache_once`, keyed by the files and the reading options); state and actions come from
the frame tables, which are small. A labelled run of one task is one "annotation", so
PlayBatchSampler draws from this reader as from the CALVIN and LIBERO ones. `split="eval"`
indexes the held-out episodes (or, without any, the training ones) for the offline evaluation.
"""

from __future__ import annotations

import hashlib
import sys
from pathlib import Path

import numpy as np

from platform.config.lerobot import LeRobotDataConfig

from .episodic import EpisodicFrames, flush_memmaps
from .lerobot_format import (
    INFO_PATH,
    STATS_PATH,
    LeRobotFormatError,
    LeRobotMeta,
    read_frames,
    read_meta,
    read_vector_stats,
)
from .lerobot_video import decode_image_rows, decode_video_rows
from .libero import sparse_label_split

__all__ = ["LeRobotDataConfig", "LeRobotDataset", "LeRobotFormatError", "task_label_split"]

CAMERAS = (("rgb_static", "static_key", "image_size_static"),
           ("rgb_gripper", "gripper_key", "image_size_gripper"))
CACHE_VERSION = 1


def task_label_split(run_task: list[str], fraction: float, seed: int) -> np.ndarray:
    """(n_runs,) bool: which task runs keep their instruction; per task string, a seeded
    permutation of its runs in the order given (docs/lerobot.md, "Sparse language labels")."""
    out = np.zeros(len(run_task), dtype=bool)
    for text in sorted(set(run_task)):
        rows = np.flatnonzero(np.asarray(run_task, dtype=object) == text)
        task_seed = int(hashlib.sha256(text.encode()).hexdigest()[:15], 16)
        out[rows] = sparse_label_split(len(rows), fraction, seed, task_seed)
    return out


def _select(vec: np.ndarray, indices: tuple[int, ...], dim: int, key: str, what: str) -> np.ndarray:
    """The chosen entries of (n, d) `vec`, zero-padded to (n, dim), float32."""
    if indices:
        if max(indices) >= vec.shape[1]:
            raise LeRobotFormatError(f"data.lerobot.{what}_indices {list(indices)}: {key!r} has "
                                     f"{vec.shape[1]} entries")
        vec = vec[:, list(indices)]
    if vec.shape[1] > dim:
        model_key = "proprio_dim" if what == "state" else "action_dim"
        raise LeRobotFormatError(f"{key!r} gives {vec.shape[1]} entries but the model takes {dim} "
                                 f"(model.{model_key}): choose {dim} with data.lerobot.{what}_indices "
                                 f"or set model.{model_key}={vec.shape[1]}")
    out = np.zeros((len(vec), dim), dtype=np.float32)
    out[:, : vec.shape[1]] = vec
    return out


def _frame_shape(meta: LeRobotMeta, key: str, size: int) -> tuple[int, int, int]:
    """(H, W, 3) a camera's frames get: (size, size, 3), or info.json's height and width."""
    if size:
        return size, size, 3
    ft = meta.features[key]
    shape, names = list(ft.get("shape", [])), list(ft.get("names") or [])
    if "height" in names and "width" in names and len(shape) == len(names):
        return int(shape[names.index("height")]), int(shape[names.index("width")]), 3
    if len(shape) != 3:
        raise LeRobotFormatError(f"{meta.root / INFO_PATH}: camera {key!r} has shape {shape}, "
                                 "expected [height, width, channels]")
    return int(shape[0]), int(shape[1]), 3


class LeRobotDataset(EpisodicFrames):
    """Windows of a LeRobot dataset as Sample dicts (keys.py): `len_vis`, `vis_start`,
    `len_lang`, `lang_start`, `lang_last_start`, `sample_batch`, `statistics`."""

    _cache_keys = tuple(name for name, _, _ in CAMERAS)  # state and actions stay in RAM
    _segment_word = "episode"
    _lang_outside = "window starts lie outside their labelled task run"

    def __init__(self, cfg: LeRobotDataConfig, split: str = "train") -> None:
        if not cfg.path:
            raise ValueError("LeRobotDataConfig.path is empty: set data.lerobot.path to the dataset root")
        if split not in ("train", "eval"):
            raise ValueError(f"split must be 'train' or 'eval', got {split!r}")
        self.cfg, self.split = cfg, split
        self.meta = meta = read_meta(cfg.path)
        for _, attr, _ in CAMERAS:
            meta.feature(getattr(cfg, attr), ("video", "image"), "camera", f"data.lerobot.{attr}")
        meta.feature(cfg.action_key, (), "vector", "data.lerobot.action_key")
        if cfg.state_key:
            meta.feature(cfg.state_key, (), "vector", "data.lerobot.state_key")
        unknown = sorted(set(cfg.episodes) - set(meta.episodes))
        if unknown:
            raise LeRobotFormatError(f"{meta.root}: data.lerobot.episodes {unknown} are not in the "
                                     f"dataset (episodes {min(meta.episodes)}..{max(meta.episodes)})")
        self.episodes = sorted(cfg.episodes) if cfg.episodes else list(meta.episodes)
        vectors = [cfg.action_key] + ([cfg.state_key] if cfg.state_key else [])
        images = sorted({getattr(cfg, a) for _, a, _ in CAMERAS
                         if meta.features[getattr(cfg, a)]["dtype"] == "image"})
        frames = read_frames(meta, self.episodes, vectors, images)
        self._frames = frames  # dropped after the cache is built
        lengths = [meta.episodes[e].length for e in self.episodes]
        self.ep_len, self.ep_start, self.ep_end = self._segments(lengths)  # ep_end inclusive
        task_idx = np.concatenate([frames[e]["task_index"] for e in self.episodes])
        missing = sorted(set(task_idx.tolist()) - set(meta.tasks))
        if missing:
            raise LeRobotFormatError(f"{meta.root}: task_index {missing[:5]} not in the tasks table")
        self.frame_task = task_idx
        self.robot_obs = np.concatenate([
            _select(frames[e][cfg.state_key], cfg.state_indices, cfg.state_dim, cfg.state_key, "state")
            if cfg.state_key else np.zeros((meta.episodes[e].length, cfg.state_dim), np.float32)
            for e in self.episodes])
        self.actions = np.concatenate([_select(frames[e][cfg.action_key], cfg.action_indices, cfg.action_dim,
                                               cfg.action_key, "action") for e in self.episodes])
        self.action_used = min(cfg.action_dim, len(cfg.action_indices) or int(
            frames[self.episodes[0]][cfg.action_key].shape[1]))
        self._arrays = self._load()
        self._frames = None
        held = set(cfg.holdout_episodes)
        train = [i for i, e in enumerate(self.episodes) if e not in held]
        rows = np.asarray(train if split == "train" or not held else
                          [i for i, e in enumerate(self.episodes) if e in held], dtype=np.int64)
        self.split_rows = rows  # rows of self.episodes this split indexes
        T = cfg.action_chunk
        self._index_windows(self.ep_start[rows], np.maximum(0, self.ep_len[rows] - T + 1))
        self._index_runs(rows, T)
        self._stats = self._compute_stats(np.asarray(train, dtype=np.int64))
        self.normalization = self._add_normalization(self._stats, np.asarray(train, dtype=np.int64))

    def _add_normalization(self, stats: dict, train: np.ndarray) -> dict:
        """Put the policy's normalisation (stats["action"], stats["robot_obs"]: mode, min, max,
        mean, std of the selected, zero-padded entries) into `stats`; returns where they came from
        (what the run's dataset.json records)."""
        cfg = self.cfg
        rows = train if len(train) else np.arange(len(self.episodes))
        take = np.concatenate([self.ep_start[r] + np.arange(self.ep_len[r]) for r in rows])
        source = {}
        for name, key, indices, dim, mode, what, values in (
                ("action", cfg.action_key, cfg.action_indices, cfg.action_dim, cfg.action_norm, "action",
                 self.actions),
                ("robot_obs", cfg.state_key, cfg.state_indices, cfg.state_dim, cfg.state_norm, "state",
                 self.robot_obs)):
            stored = read_vector_stats(self.meta.root, key) if key and cfg.stats_source == "auto" else None
            if stored is not None:  # padded entries get 0 everywhere: a constant, left unscaled
                entry = {n: _select(v[None], indices, dim, key, what)[0] for n, v in stored.items()}
                source[name] = STATS_PATH
            else:
                v = np.asarray(values[take], dtype=np.float64)
                entry = {"min": v.min(0), "max": v.max(0), "mean": v.mean(0), "std": v.std(0)}
                source[name] = f"computed from the {len(rows)} training episodes"
            stats[name] = {**stats.get(name, {}), "mode": mode,
                           **{n: [float(x) for x in entry[n]] for n in ("min", "max", "mean", "std")}}
        return {"action": {"mode": cfg.action_norm, "stats": source["action"]},
                "state": {"mode": cfg.state_norm, "stats": source["robot_obs"]}}

    # ---- language: runs of one task_index inside an episode ---------------------------------
    def _index_runs(self, rows: np.ndarray, T: int) -> None:
        """Task runs of the split's episodes, their label split and the annotation index."""
        starts, ends, texts, eps = [], [], [], []
        for r in rows:
            s, e = int(self.ep_start[r]), int(self.ep_end[r])
            t = self.frame_task[s : e + 1]
            cut = np.flatnonzero(np.diff(t)) + 1
            for a, b in zip(np.r_[0, cut], np.r_[cut, len(t)], strict=True):
                starts.append(s + a), ends.append(s + b - 1), eps.append(int(r))
                texts.append(self.meta.tasks[int(t[a])])
        self.run_start = np.asarray(starts, dtype=np.int64)
        self.run_end = np.asarray(ends, dtype=np.int64)
        self.run_episode = np.asarray(eps, dtype=np.int64)
        self.run_text = texts
        self.run_labelled = task_label_split(texts, self.cfg.lang_fraction, self.cfg.split_seed)
        lab = np.flatnonzero(self.run_labelled & (self.run_end - self.run_start + 1 >= T))
        self.lang_run = lab
        self.lang_text = [texts[i] for i in lab]
        self.lang_start = self.run_start[lab]
        self.lang_last_start = self.run_end[lab] - T + 1

    def instruction_at(self, frame_ids: np.ndarray) -> list[str]:
        """The task string of each frame (whether or not its run is labelled for training)."""
        return [self.meta.tasks[int(i)] for i in self.frame_task[np.asarray(frame_ids, dtype=np.int64)]]

    # ---- storage -----------------------------------------------------------------------------
    def _sources(self) -> dict[str, list[Path]]:
        """The files each camera key is read from."""
        out: dict[str, list[Path]] = {}
        for _, attr, _ in CAMERAS:
            key = getattr(self.cfg, attr)
            refs = [self.meta.episodes[e] for e in self.episodes]
            files = [r.videos[key][0] for r in refs] if key in refs[0].videos else [r.data_file for r in refs]
            out[key] = sorted(set(files))
        return out

    def _fingerprint(self) -> dict:
        """What the cache is built from: info.json, the camera files (size, mtime), the options."""
        c, info = self.cfg, self.meta.root / INFO_PATH
        files = {k: [[str(p), p.stat().st_size, p.stat().st_mtime_ns] for p in v if p.is_file()]
                 for k, v in self._sources().items()}
        return {"info_sha1": hashlib.sha1(info.read_bytes()).hexdigest(), "files": files,
                "episodes": self.episodes, "keys": [c.static_key, c.gripper_key],
                "sizes": [c.image_size_static, c.image_size_gripper] if c.resize else [0, 0],
                "version": CACHE_VERSION}

    def _load(self) -> dict[str, np.ndarray]:
        """Camera frames of all selected episodes: the memmap cache (built once) or RAM."""
        cfg = self.cfg
        self._cache_path: Path | None = None
        if not cfg.use_cache:
            out = {name: np.empty((self.num_frames, *shape), np.uint8) for name, shape in self._shapes().items()}
            self._decode(out)
            return out
        base = Path(cfg.cache_dir) if cfg.cache_dir else Path(cfg.path) / ".cache_lerobot"
        return self._build_and_open(base, self._fingerprint(), self._write_cache)

    def _shapes(self) -> dict[str, tuple[int, int, int]]:
        c = self.cfg
        return {name: _frame_shape(self.meta, getattr(c, attr), getattr(c, size) if c.resize else 0)
                for name, attr, size in CAMERAS}

    def _write_cache(self, tmp: Path) -> dict[str, list[int]]:
        """Decode every camera frame into .npy memory maps in `tmp`; returns their shapes."""
        print(f"[lerobot cache] decoding {self.num_frames} frames of {len(self.episodes)} episodes "
              f"into {tmp.parent}", file=sys.stderr, flush=True)
        out = {name: np.lib.format.open_memmap(tmp / f"{name}.npy", mode="w+", dtype=np.uint8,
                                               shape=(self.num_frames, *shape))
               for name, shape in self._shapes().items()}
        self._decode(out)
        return flush_memmaps(out)

    def _decode(self, out: dict[str, np.ndarray]) -> None:
        """Fill out[rgb_static], out[rgb_gripper] (N, H, W, 3) from the videos or images."""
        cfg, meta = self.cfg, self.meta
        done: dict[tuple[str, tuple], str] = {}
        for name, attr, size_attr in CAMERAS:
            key = getattr(cfg, attr)
            size = getattr(cfg, size_attr) if cfg.resize else 0
            same = done.get((key, out[name].shape))
            if same is not None:  # one camera serving both roles: decode once
                out[name][:] = out[same]
                continue
            by_file: dict[Path, list[tuple[np.ndarray, np.ndarray]]] = {}
            for r, ep in enumerate(self.episodes):
                rows = self.ep_start[r] + np.arange(self.ep_len[r])
                ref = meta.episodes[ep]
                if meta.features[key]["dtype"] == "image":
                    decode_image_rows(self._frames[ep][key], rows, out[name], size, key, ref.data_file)
                    continue
                path, start = ref.videos[key]
                by_file.setdefault(path, []).append((start + self._frames[ep]["timestamp"], rows))
            for path, parts in by_file.items():
                decode_video_rows(path, np.concatenate([t for t, _ in parts]), np.concatenate([r for _, r in parts]),
                                  out[name], size, cfg.tolerance_s, key)
            done[(key, out[name].shape)] = name

    def _vectors(self) -> tuple[np.ndarray, np.ndarray]:
        """(robot_obs, actions): read from the frame tables into RAM (they are small)."""
        return self.robot_obs, self.actions

    def episode_of(self, frame_ids: np.ndarray | int) -> np.ndarray:
        """Row in `self.episodes` of each global frame id."""
        return self._segment_of(frame_ids)

    def __repr__(self) -> str:
        return (f"LeRobotDataset({self.cfg.path}, {self.meta.version}, split={self.split}, "
                f"episodes={len(self.split_rows)}/{len(self.episodes)}, runs={len(self.run_text)}, "
                f"labelled={int(self.run_labelled.sum())}, frames={self.num_frames})")

