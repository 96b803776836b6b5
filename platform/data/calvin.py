"""Reader of CALVIN-format splits (official task_D_D / ABC / ABCD / debug, and our collector's).

Format (docs/calvin.md, "Dataset layout" to "Language annotations"):
`<root>/<split>/episode_XXXXXXX.npz` holds ONE FRAME each; `ep_start_end_ids.npy` lists contiguous segments as inclusive [start, end] frame ids (ids need
not start at 0, and segments can have gaps); `lang_annotations/auto_lang_ann.npy` is a pickled
dict with `language.ann`, `language.task` and `info.indx` (inclusive (start, end));
`scene_info.npy` ({scene: [first, last]}) is optional and, in the official splits, only in
`training/` (covering the validation ids too); `statistics.yaml` holds normalisation entries in
Hydra `_target_` style. Splits: D (task_D_D, one scene), ABC and ABCD (several scenes; scenes A
and C store the blocks in another slot order, see `scene_obs`), debug; their `validation/` is
env D. Language: `lang_folder` picks `lang_annotations` or one of the extra embedding folders
(`lang_clip_ViTB32`, `lang_paraphrase-MiniLM-L3-v2`, ...), same layout, other `language.emb`.

A window starting at frame t (shapes: T = action_chunk, v = foresight):
    obs      frame t                      rgb_static, rgb_gripper, robot_obs
    actions  rel_actions[t : t+T]         needs t + T - 1 <= segment end
    future   frame min(t + v, seg_end)    MGF target
    goal     frame min(t + j, seg_end)    j from goal_sampling (paper or authors mode)
A language window starts anywhere in [ann_start, ann_end - T + 1]; its goal and future may
run past the annotation up to the segment end, as in the authors' loader.
"""

from __future__ import annotations

import copy
import warnings
from pathlib import Path

import numpy as np

from platform.config.calvin import CalvinDataConfig

from . import keys as K
from .cache import (
    CalvinFormatError,
    FrameCache,
    files_digest,
    load_frame,
    make_fingerprint,
    open_or_build_cache,
)
from .calvin_format import (
    load_lang_file,
    load_scene_info,
    load_segments,
    naming_pattern,
    parse_statistics,
)
from .errors import load_pickled_npy
from .goal_sampling import goal_frames, goal_offsets
from .windows import WindowIndex

__all__ = ["CalvinDataConfig", "CalvinDataset", "CalvinFormatError", "parse_statistics"]

# scene_obs block slots [6:12], [12:18], [18:24] follow each scene YAML's object order
# (docs/calvin.md, "Block-slot order of scenes A and C"): A lists pink, blue, red and C lists
# blue, red, pink. Source slot of red, blue, pink:
_BLOCK_ORDER = {"calvin_scene_A": (2, 1, 0), "calvin_scene_C": (1, 0, 2)}


class CalvinDataset(WindowIndex):
    """Windows of one CALVIN-format split, as Sample dicts (keys.py).

    `sample(t, rng)` returns one window; `sample_batch(ts, rng)` returns stacked arrays, gathered
    from the memory-mapped cache (`use_cache`) or read from the npz files (naive path).
    """

    def __init__(self, cfg: CalvinDataConfig):
        if not cfg.path:
            raise ValueError(
                "CalvinDataConfig.path is empty: set it to the split root (containing training/)"
            )
        self.cfg = cfg
        self.split_dir = Path(cfg.path) / cfg.split
        if not self.split_dir.is_dir():
            raise FileNotFoundError(f"CALVIN split folder not found: {self.split_dir}")
        self.segments = load_segments(self.split_dir / "ep_start_end_ids.npy")
        self._starts, self._ends = self.segments[:, 0], self.segments[:, 1]
        self.frame_ids = np.concatenate(
            [np.arange(s, e + 1, dtype=np.int64) for s, e in self.segments]
        )
        self._prefix, self._digits = naming_pattern(self.split_dir)
        for fid in (self.frame_ids[0], self.frame_ids[-1]):
            if not self.frame_path(int(fid)).is_file():
                raise FileNotFoundError(f"CALVIN frame file not found: {self.frame_path(int(fid))}")
        T = cfg.action_chunk
        n_win = np.maximum(0, self._ends - self._starts + 2 - T)  # starts s .. e - T + 1
        self._index_windows(self._starts, n_win)
        self._load_lang()
        # the official splits keep scene_info.npy in training/ only, covering the union of the
        # training and validation frame ids (docs/calvin.md, "scene_info.npy"), so validation/
        # reads its sibling's
        info_path = self.split_dir / "scene_info.npy"
        if not info_path.is_file():
            info_path = Path(cfg.path) / "training" / "scene_info.npy"
        self.scene_info = load_scene_info(info_path)
        self._stats = parse_statistics(self.split_dir / "statistics.yaml")
        self._cache: FrameCache | None = None
        self._first_values: dict[str, np.ndarray] = {}  # naive path: shapes every frame must have
        if cfg.use_cache:
            cache_dir = (
                Path(cfg.cache_dir) if cfg.cache_dir else Path(cfg.path) / f".cache_{cfg.split}"
            )
            self._cache = open_or_build_cache(
                cache_dir,
                self.cache_fingerprint(),
                self.frame_ids,
                self.frame_path,
                progress_every=cfg.cache_progress_every,
                workers=cfg.cache_workers,
            )

    def cache_fingerprint(self) -> dict:
        """What the frame cache must have been built from: ids, segments and every frame
        file's size and mtime (an edited frame invalidates the cache)."""
        paths = [self.frame_path(int(f)) for f in self.frame_ids]
        return make_fingerprint(self.frame_ids, self.segments, paths[0].name, paths[-1].name,
                                files_digest(paths, self.cfg.cache_workers))

    # ---- index (len_vis, vis_start, len_lang: WindowIndex) ---------------------------------
    def frame_path(self, frame_id: int) -> Path:
        """The per-frame npz file of `frame_id`."""
        return self.split_dir / f"{self._prefix}{frame_id:0{self._digits}d}.npz"

    def segment_end(self, frame_ids: np.ndarray | int) -> np.ndarray:
        """Inclusive end of the segment containing each frame id; KeyError outside segments."""
        f = np.asarray(frame_ids, dtype=np.int64)
        seg = np.searchsorted(self._starts, f, side="right") - 1
        ok = (seg >= 0) & (f <= self._ends[np.maximum(seg, 0)])
        if not np.all(ok):
            raise KeyError(
                f"frame ids outside every segment of {self.split_dir}: {np.atleast_1d(f[~ok])[:5].tolist()}"
            )
        return self._ends[seg]

    def scene_of(self, frame_id: int) -> str | None:
        """Scene name from scene_info.npy (None if the file is absent or no range matches)."""
        for name, (lo, hi) in self.scene_info.items():
            if lo <= frame_id <= hi:
                return name
        return None

    def statistics(self) -> dict:
        """{"robot_obs": {"mean", "std"}, ["scene_obs": ...], "act_min_bound", "act_max_bound"}."""
        return copy.deepcopy(self._stats)

    # ---- samples -------------------------------------------------------------------------
    def sample(
        self, frame_id: int, rng: np.random.Generator, lang_index: int | None = None
    ) -> dict:
        """One Sample dict for the window starting at `frame_id` (see module docstring)."""
        lang = None if lang_index is None else np.array([lang_index])
        batch = self.sample_batch(np.array([frame_id]), rng, lang)
        out = {k: batch[k][0] for k in K.ALL}
        out[K.FRAME_ID] = int(out[K.FRAME_ID])
        out[K.HAS_LANG] = bool(out[K.HAS_LANG])
        out[K.LANG_TEXT] = str(out[K.LANG_TEXT])
        return out

    def sample_batch(
        self,
        frame_ids: np.ndarray,
        rng: np.random.Generator,
        lang_indices: np.ndarray | None = None,
    ) -> dict:
        """Stacked Samples: images (B, H, W, 3) uint8, ACTIONS (B, T, 7), ROBOT_OBS (B, 15),
        LANG_TEXT list[str], HAS_LANG (B,) bool, FRAME_ID (B,) int64."""
        cfg, T = self.cfg, self.cfg.action_chunk
        t = np.asarray(frame_ids, dtype=np.int64).ravel()
        seg_end = self.segment_end(t)
        if np.any(t + T - 1 > seg_end):
            bad = t[t + T - 1 > seg_end][:5].tolist()
            raise ValueError(f"windows starting at {bad} leave the segment before {T} actions")
        if lang_indices is not None:
            li = np.asarray(lang_indices, dtype=np.int64).ravel()
            if li.shape != t.shape or np.any((li < 0) | (li >= self.len_lang)):
                raise IndexError(f"lang_indices must be {t.shape[0]} ints in [0, {self.len_lang})")
            outside = (t < self.lang_start[li]) | (t > self.lang_last_start[li])
            if outside.any():
                raise ValueError(
                    f"window starts {t[outside][:5].tolist()} are outside their annotation's start range"
                )
        offsets = goal_offsets(
            rng,
            len(t),
            mode=cfg.goal_offset_mode,
            p=cfg.goal_p,
            low=cfg.goal_min,
            high=cfg.goal_max,
            action_chunk=T,
        )
        goal = goal_frames(t, offsets, seg_end)
        future = np.minimum(t + cfg.foresight, seg_end)
        act_ids = t[:, None] + np.arange(T)
        B = len(t)
        static = self._read("rgb_static", np.concatenate([t, goal, future]))
        gripper = self._read("rgb_gripper", np.concatenate([t, future]))
        out = {
            K.RGB_STATIC: static[:B],
            K.RGB_GRIPPER: gripper[:B],
            K.ROBOT_OBS: self._read("robot_obs", t),
            K.ACTIONS: self._read("rel_actions", act_ids),
            K.GOAL_RGB_STATIC: static[B : 2 * B],
            K.FUTURE_RGB_STATIC: static[2 * B :],
            K.FUTURE_RGB_GRIPPER: gripper[B:],
            K.FRAME_ID: t.copy(),
            K.GOAL_FRAME_ID: goal.copy(),
        }
        if lang_indices is None:
            out[K.LANG_TEXT] = [""] * B
            out[K.HAS_LANG] = np.zeros(B, dtype=bool)
        else:
            out[K.LANG_TEXT] = [self.lang_text[i] for i in li]
            out[K.HAS_LANG] = np.ones(B, dtype=bool)
        return out

    def scene_obs(self, frame_ids: np.ndarray, canonical_block_order: bool = True) -> np.ndarray:
        """(*ids.shape, 24) float32 scene_obs; with canonical_block_order, block slots are
        reordered to red, blue, pink for scenes A and C (by scene_info.npy), as B and D are."""
        f = np.asarray(frame_ids, dtype=np.int64)
        obs = np.array(self._read("scene_obs", f), dtype=np.float32, copy=True)
        if canonical_block_order and self.scene_info:
            flat_ids, flat = f.reshape(-1), obs.reshape(-1, 24)
            for name, (lo, hi) in self.scene_info.items():
                order = _BLOCK_ORDER.get(name)
                rows = np.nonzero((flat_ids >= lo) & (flat_ids <= hi))[0] if order else []
                if len(rows):
                    blocks = flat[rows, 6:24].reshape(-1, 3, 6)
                    flat[rows, 6:24] = blocks[:, list(order)].reshape(-1, 18)
        return obs

    def scenes(self) -> dict[str, int]:
        """{scene name: number of this split's frames in it} (frames outside scene_info: None)."""
        out: dict = {}
        for name, (lo, hi) in self.scene_info.items():
            n = int(((self.frame_ids >= lo) & (self.frame_ids <= hi)).sum())
            if n:
                out[name] = n
        covered = sum(out.values())
        if covered < len(self.frame_ids):
            out[None] = len(self.frame_ids) - covered
        return out

    def lang_embeddings(self) -> np.ndarray:
        """(N_lang, 1, D) `language.emb` of the usable annotations (loaded on demand); D is the
        lang_folder's model (384 for lang_annotations' MiniLM-L6, 512 for lang_clip_ViTB32)."""
        ann = load_lang_file(self._lang_path)
        if "emb" not in ann["language"]:
            raise CalvinFormatError(f"{self._lang_path}: missing key 'language.emb'")
        emb = np.asarray(ann["language"]["emb"])
        if len(emb) != len(ann["language"]["ann"]):
            raise CalvinFormatError(f"{self._lang_path}: language.emb has {len(emb)} rows for "
                                    f"{len(ann['language']['ann'])} annotations")
        return emb[self._lang_rows]

    def val_embeddings(self) -> dict[str, dict]:
        """Rollout-time `<lang_folder>/embeddings.npy` of this split (validation):
        {task: {"emb": (n, 1, D), "ann": [sentences]}}; CALVIN instructs with ann[0]."""
        path = self.split_dir / self.cfg.lang_folder / "embeddings.npy"
        if not path.is_file():
            raise FileNotFoundError(f"CALVIN rollout embeddings not found: {path}")
        data = load_pickled_npy(path, "a pickled dict {task: {'emb', 'ann'}}")
        if not isinstance(data, dict):
            raise CalvinFormatError(f"{path}: expected a pickled dict {{task: {{'emb', 'ann'}}}}")
        for task, entry in data.items():
            if not isinstance(entry, dict) or "emb" not in entry or "ann" not in entry:
                raise CalvinFormatError(f"{path}: task {task!r} lacks 'emb' or 'ann'")
        return data

    # ---- storage -------------------------------------------------------------------------
    def read_frames(self, key: str, frame_ids: np.ndarray) -> np.ndarray:
        """Stored values of `key` (e.g. a camera) at `frame_ids`: what frozen caches encode."""
        return self._read(key, frame_ids)

    def _read(self, key: str, frame_ids: np.ndarray) -> np.ndarray:
        """Values of `key` for an array of frame ids of any shape: (*ids.shape, *value.shape)."""
        if self._cache is not None:
            return self._cache.gather(key, frame_ids)
        # naive path: one npz per distinct frame, as CALVIN's own DiskDataset does
        ids = np.asarray(frame_ids, dtype=np.int64)
        uniq, inv = np.unique(ids.ravel(), return_inverse=True)
        first = self._first_values.get(key)
        if first is None:
            first = self._first_values[key] = load_frame(self.frame_path(int(self.frame_ids[0])), (key,))[key]
        if uniq.size == 0:  # empty batch: still give the right trailing shape and dtype
            return np.empty(ids.shape + first.shape, dtype=first.dtype)
        frames = []
        for f in uniq:
            value = load_frame(self.frame_path(int(f)), (key,))[key]
            if value.shape != first.shape:  # the cache build checks the same (cache._build)
                raise CalvinFormatError(
                    f"{self.frame_path(int(f))}: key {key!r} has shape {value.shape}, first frame "
                    f"{self.frame_path(int(self.frame_ids[0])).name} has {first.shape}")
            frames.append(value)
        values = np.stack(frames)
        return values[inv].reshape(ids.shape + values.shape[1:])

    def _load_lang(self) -> None:
        T = self.cfg.action_chunk
        self.lang_text: list[str] = []
        self.lang_task: list[str] = []
        starts, last_starts, rows = [], [], []
        self._lang_path = self.split_dir / self.cfg.lang_folder / "auto_lang_ann.npy"
        self.lang_dropped = 0
        n_ann = 0
        if not self.cfg.lang_folder:
            self.lang_problem = "data.calvin.lang_folder is '' (no language annotations are read)"
        elif not self._lang_path.is_file() and not self.cfg.lang_required:
            self.lang_problem = f"{self._lang_path}: not found (data.calvin.lang_required=false)"
        if self.cfg.lang_folder and (self._lang_path.is_file() or self.cfg.lang_required):
            if not self._lang_path.parent.is_dir():
                found = sorted(p.name for p in self.split_dir.glob("lang_*") if p.is_dir())
                raise FileNotFoundError(
                    f"CALVIN language folder not found: {self._lang_path.parent} (lang_folder="
                    f"{self.cfg.lang_folder!r}; this split has {found or 'none'})")
            ann = load_lang_file(self._lang_path)
            texts, tasks, indx = (
                ann["language"]["ann"],
                ann["language"]["task"],
                ann["info"]["indx"],
            )
            if not (len(texts) == len(tasks) == len(indx)):
                raise CalvinFormatError(
                    f"{self._lang_path}: language.ann ({len(texts)}), language.task ({len(tasks)}) and info.indx ({len(indx)}) differ in length"
                )
            n_ann = len(texts)
            if n_ann == 0:
                self._no_annotations()
            for row, ((s, e), text, task) in enumerate(zip(indx, texts, tasks, strict=True)):
                s, e = int(s), int(e)
                try:
                    seg_end = int(self.segment_end(s))
                except KeyError:
                    self.lang_dropped += 1
                    continue
                last = min(e, seg_end) - T + 1
                if last < s:  # annotation too short for one action chunk
                    self.lang_dropped += 1
                    continue
                starts.append(s)
                last_starts.append(last)
                rows.append(row)
                self.lang_text.append(str(text))
                self.lang_task.append(str(task))
        if self.lang_dropped:
            warnings.warn(
                f"{self._lang_path}: dropped {self.lang_dropped} annotations outside a segment "
                f"or shorter than action_chunk={T}",
                stacklevel=3,
            )
        if self._lang_path.is_file() and not self.lang_text:
            self.lang_problem = (
                f"{self._lang_path}: holds no annotations (key 'language.ann' is empty)" if n_ann == 0 else
                f"{self._lang_path}: all {n_ann} annotations of key 'info.indx' lie outside the "
                f"segments of ep_start_end_ids.npy or are shorter than action_chunk={T}")
        self.lang_start = np.asarray(starts, dtype=np.int64)
        self.lang_last_start = np.asarray(last_starts, dtype=np.int64)
        self._lang_rows = np.asarray(rows, dtype=np.int64)

    def _no_annotations(self) -> None:
        """An auto_lang_ann.npy without annotations is a missing one: refused while
        data.calvin.lang_required, else read as zero annotations with a warning."""
        what = f"{self._lang_path}: holds no annotations (key 'language.ann' is empty)"
        if self.cfg.lang_required:
            raise CalvinFormatError(
                f"{what}, but data.calvin.lang_required=true; fix the annotations, or set "
                "data.calvin.lang_required=false to read this split without language")
        warnings.warn(f"{what}: reading the split without language "
                      "(data.calvin.lang_required=false)", stacklevel=4)

    def __repr__(self) -> str:
        return (
            f"CalvinDataset({self.split_dir}, frames={len(self.frame_ids)}, segments={len(self.segments)}, "
            f"len_vis={self.len_vis}, len_lang={self.len_lang}, cache={self._cache is not None})"
        )
