"""What the LeRobot and LIBERO readers share: frames stored as consecutive segments (LeRobot
episodes, LIBERO demos) with the camera frames in a memory-mapped cache, sampled as windows.

A reader calls `_segments` with each segment's length, sets `cfg` (action_chunk, foresight and
the goal options), `_arrays`, `_cache_path`, `lang_text`, `lang_start`, `lang_last_start`, and
says where its state and actions live (`_vectors`). Storage, loading and the language split
stay in the readers; so do their names for a segment (`episode_of`, `demo_of`).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from . import keys as K
from .cache import build_cache_once
from .goal_sampling import goal_frames, goal_offsets
from .windows import WindowIndex


def open_cache(cache: Path, keys: tuple[str, ...]) -> dict[str, np.ndarray]:
    """The cache's arrays `keys` as read-only memory maps."""
    return {k: np.load(cache / f"{k}.npy", mmap_mode="r") for k in keys}


def flush_memmaps(out: dict[str, np.ndarray]) -> dict[str, list[int]]:
    """Flush freshly written .npy memory maps; returns their shapes (what build_cache_once records)."""
    shapes = {k: list(v.shape) for k, v in out.items()}
    for v in out.values():
        v.flush()
    return shapes


class EpisodicFrames(WindowIndex):
    """Segment index, cache reopening, statistics and window sampling over segmented frames."""

    cfg: Any
    _arrays: dict[str, np.ndarray] | None
    _cache_path: Path | None
    _cache_keys: tuple[str, ...]  # arrays the memmap cache holds (what workers reopen)
    _segment_word: str  # "episode" / "demo": the reader's word in error messages
    _lang_outside: str  # the error when a window lies outside its language annotation
    lang_start: np.ndarray
    lang_last_start: np.ndarray

    def _segments(self, lengths: np.ndarray | list[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(length, first frame, last frame inclusive) of each segment, int64; kept for the index."""
        n = np.asarray(lengths, dtype=np.int64)
        start = np.concatenate([[0], np.cumsum(n)[:-1]]).astype(np.int64)
        self._seg_len, self._seg_start, self._seg_end = n, start, start + n - 1
        return self._seg_len, self._seg_start, self._seg_end

    def _vectors(self) -> tuple[np.ndarray, np.ndarray]:
        """(robot_obs, actions) over all frames: in RAM or in the cache, per reader."""
        raise NotImplementedError

    # ---- storage -----------------------------------------------------------------------------
    def _build_and_open(self, base: Path, fingerprint: dict,
                        write: Callable[[Path], dict[str, list[int]]]) -> dict[str, np.ndarray]:
        """The cache under `base` named by the fingerprint's hash: built once, then memory-mapped."""
        name = hashlib.sha1(json.dumps(fingerprint, sort_keys=True).encode()).hexdigest()[:12]
        self._cache_path = build_cache_once(base / name, fingerprint, write)
        return open_cache(self._cache_path, self._cache_keys)

    def __getstate__(self) -> dict:
        """Pickle without the memory maps (DataLoader workers reopen them)."""
        state = dict(self.__dict__)
        if state.get("_cache_path") is not None:
            state["_arrays"] = None
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        if self._arrays is None:
            self._arrays = open_cache(self._cache_path, self._cache_keys)

    def _compute_stats(self, rows: np.ndarray | None = None) -> dict:
        """robot_obs mean/std and action bounds over the frames of segment `rows` (None or none: all)."""
        robot, act = self._vectors()
        if rows is not None and len(rows):
            take = np.concatenate([self._seg_start[r] + np.arange(self._seg_len[r]) for r in rows])
            robot, act = robot[take], act[take]
        robot, act = np.asarray(robot, dtype=np.float64), np.asarray(act)
        return {"robot_obs": {"mean": robot.mean(0).tolist(), "std": robot.std(0).tolist()},
                "act_min_bound": act.min(0).tolist(), "act_max_bound": act.max(0).tolist()}

    # ---- index -------------------------------------------------------------------------------
    @property
    def num_frames(self) -> int:
        """Total frames over all segments the reader holds."""
        return int(self._seg_len.sum())

    def _segment_of(self, frame_ids: np.ndarray | int) -> np.ndarray:
        """Segment row of each global frame id; KeyError outside [0, num_frames)."""
        f = np.asarray(frame_ids, dtype=np.int64)
        if np.any((f < 0) | (f >= self.num_frames)):
            raise KeyError(f"frame ids outside [0, {self.num_frames})")
        return np.searchsorted(self._seg_start, f, side="right") - 1

    def statistics(self) -> dict:
        """{"robot_obs": {"mean", "std"}, "act_min_bound", "act_max_bound"}, a copy per call."""
        return json.loads(json.dumps(self._stats))

    # ---- samples -----------------------------------------------------------------------------
    def sample_batch(self, frame_ids: np.ndarray, rng: np.random.Generator,
                     lang_indices: np.ndarray | None = None) -> dict:
        """Stacked Samples (keys.py) for windows starting at global `frame_ids`."""
        cfg, T = self.cfg, self.cfg.action_chunk
        t = np.asarray(frame_ids, dtype=np.int64).ravel()
        end = self._seg_end[self._segment_of(t)]
        if np.any(t + T - 1 > end):
            raise ValueError(f"windows starting at {t[t + T - 1 > end][:5].tolist()} leave their "
                             f"{self._segment_word} before {T} actions")
        if lang_indices is not None:
            li = np.asarray(lang_indices, dtype=np.int64).ravel()
            if li.shape != t.shape or np.any((li < 0) | (li >= self.len_lang)):
                raise IndexError(f"lang_indices must be {t.shape[0]} ints in [0, {self.len_lang})")
            # An annotation's window starts lie inside one segment, and t's window fits its own,
            # so this also catches a start in another segment than the annotation's.
            if np.any((t < self.lang_start[li]) | (t > self.lang_last_start[li])):
                raise ValueError(self._lang_outside)
        if cfg.goal_mode == "final":
            goal = end
        else:
            offsets = goal_offsets(rng, len(t), mode=cfg.goal_offset_mode, p=cfg.goal_p,
                                   low=cfg.goal_min, high=cfg.goal_max, action_chunk=T)
            goal = goal_frames(t, offsets, end)
        future = np.minimum(t + cfg.foresight, end)
        B, a = len(t), self._arrays
        robot_obs, actions = self._vectors()
        static = a["rgb_static"][np.concatenate([t, goal, future])]
        gripper = a["rgb_gripper"][np.concatenate([t, future])]
        labelled = lang_indices is not None
        return {
            K.RGB_STATIC: static[:B], K.RGB_GRIPPER: gripper[:B], K.ROBOT_OBS: np.asarray(robot_obs[t]),
            K.ACTIONS: np.asarray(actions[t[:, None] + np.arange(T)]),
            K.GOAL_RGB_STATIC: static[B : 2 * B], K.FUTURE_RGB_STATIC: static[2 * B :],
            K.FUTURE_RGB_GRIPPER: gripper[B:], K.FRAME_ID: t.copy(), K.GOAL_FRAME_ID: goal.copy(),
            K.LANG_TEXT: [self.lang_text[i] for i in li] if labelled else [""] * B,
            K.HAS_LANG: np.full(B, labelled, dtype=bool),
        }

    def read_frames(self, key: str, frame_ids: np.ndarray) -> np.ndarray:
        """Stored values of `key` (e.g. a camera) at global `frame_ids`: what frozen caches encode."""
        return np.asarray(self._arrays[key][np.asarray(frame_ids, dtype=np.int64)])

    def sample(self, frame_id: int, rng: np.random.Generator, lang_index: int | None = None) -> dict:
        """One Sample dict for the window starting at global `frame_id`."""
        lang = None if lang_index is None else np.array([lang_index])
        batch = self.sample_batch(np.array([frame_id]), rng, lang)
        out = {k: batch[k][0] for k in K.ALL}
        out[K.FRAME_ID], out[K.HAS_LANG] = int(out[K.FRAME_ID]), bool(out[K.HAS_LANG])
        out[K.LANG_TEXT] = str(out[K.LANG_TEXT])
        return out
