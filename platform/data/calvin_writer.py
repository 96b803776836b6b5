"""Writer for CALVIN's on-disk split format (one episode_XXXXXXX.npz per frame + metadata)."""

from __future__ import annotations

import io
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import yaml

from platform.files import atomic_write_bytes

from .calvin_format import usable_std

FRAME_KEYS = {"rgb_static": np.uint8, "rgb_gripper": np.uint8, "actions": np.float32,
              "rel_actions": np.float32, "robot_obs": np.float32, "scene_obs": np.float32}
VECTOR_SHAPES = {"actions": (7,), "rel_actions": (7,), "robot_obs": (15,), "scene_obs": (24,)}
EMB_DIM = 384  # paraphrase-MiniLM-L6-v2, CALVIN's default (docs/calvin.md, "auto_lang_ann.npy")


def frame_path(split_dir: Path, frame_id: int) -> Path:
    """CALVIN's 7-digit zero-padded per-frame file name."""
    return Path(split_dir) / f"episode_{frame_id:07d}.npz"


def _atomic_npy(path: Path, arr: object) -> None:
    """np.save to bytes, then atomic write (pickled objects allowed, as CALVIN does)."""
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=True)
    atomic_write_bytes(path, buf.getvalue())


class StatsAccumulator:
    """Running sums (count, sum, sum of squares, min, max) per vector key, mergeable across parts."""

    def __init__(self) -> None:
        """Start empty."""
        self.sums: dict[str, dict[str, np.ndarray | int]] = {}

    def add(self, key: str, x: np.ndarray) -> None:
        """Accumulate one vector."""
        x = np.asarray(x, dtype=np.float64)
        s = self.sums.get(key)
        if s is None:
            self.sums[key] = {"n": 1, "sum": x.copy(), "sumsq": x * x, "min": x.copy(), "max": x.copy()}
            return
        s["n"] += 1
        s["sum"] += x
        s["sumsq"] += x * x
        s["min"] = np.minimum(s["min"], x)
        s["max"] = np.maximum(s["max"], x)

    @staticmethod
    def merge(parts: Sequence[dict]) -> dict:
        """Merge several `sums` dicts into one."""
        out: dict = {}
        for sums in parts:
            for k, s in sums.items():
                if k not in out:
                    out[k] = {kk: (v.copy() if isinstance(v, np.ndarray) else v) for kk, v in s.items()}
                else:
                    o = out[k]
                    o["n"] += s["n"]
                    o["sum"] = o["sum"] + s["sum"]
                    o["sumsq"] = o["sumsq"] + s["sumsq"]
                    o["min"] = np.minimum(o["min"], s["min"])
                    o["max"] = np.maximum(o["max"], s["max"])
        return out


class CalvinSplitWriter:
    """Writes frames as CALVIN npz files with consecutive ids and records segments."""

    def __init__(self, split_dir: Path, start_frame_id: int = 0) -> None:
        """Write into split_dir, numbering frames from start_frame_id."""
        self.split_dir = Path(split_dir)
        self.split_dir.mkdir(parents=True, exist_ok=True)
        self.next_id = int(start_frame_id)
        self._ep_start: int | None = None
        self.segments: list[tuple[int, int]] = []
        self.stats = StatsAccumulator()

    def add_frame(self, frame: dict) -> int:
        """Validate and write one frame; return its frame id."""
        out = {}
        for key, dtype in FRAME_KEYS.items():
            if key not in frame:
                raise ValueError(f"frame is missing key {key!r}")
            arr = np.asarray(frame[key])
            if key in VECTOR_SHAPES and arr.shape != VECTOR_SHAPES[key]:
                raise ValueError(f"frame[{key!r}] must have shape {VECTOR_SHAPES[key]}, got {arr.shape}")
            if key.startswith("rgb") and (arr.ndim != 3 or arr.shape[2] != 3):
                raise ValueError(f"frame[{key!r}] must be (H, W, 3), got {arr.shape}")
            out[key] = arr.astype(dtype, copy=False)
        fid = self.next_id
        np.savez(frame_path(self.split_dir, fid), **out)  # uncompressed: collection speed first
        for key in ("robot_obs", "scene_obs", "actions", "rel_actions"):
            self.stats.add(key, out[key])
        if self._ep_start is None:
            self._ep_start = fid
        self.next_id += 1
        return fid

    def end_episode(self) -> tuple[int, int] | None:
        """Close the current contiguous segment; return its inclusive (start, end) ids."""
        if self._ep_start is None:
            return None
        seg = (self._ep_start, self.next_id - 1)
        self.segments.append(seg)
        self._ep_start = None
        return seg


def _normalize_entry(s: dict) -> list[dict]:
    """CALVIN's statistics.yaml entry: a NormalizeVector with mean and std; a constant
    column gets std 1.0 (usable_std), so the reader and CALVIN's own loader never divide by 0."""
    n = max(int(s["n"]), 1)
    mean = [float(x) for x in s["sum"] / n]
    std = np.sqrt(np.maximum(s["sumsq"] / n - np.square(mean), 0.0))
    return [{"_target_": "calvin_agent.utils.transforms.NormalizeVector",
             "mean": mean, "std": usable_std(mean, [float(x) for x in std])}]


def write_split_metadata(split_dir: Path, segments: Sequence[tuple[int, int]],
                         annotations: Sequence[tuple[int, int, str, str]], scene_name: str = "playtable",
                         embed_text: Callable[[list[str]], np.ndarray] | None = None,
                         stats_sums: dict | None = None) -> dict:
    """Write ep_start_end_ids.npy, ep_lens.npy, scene_info.npy, statistics.yaml and
    lang_annotations/auto_lang_ann.npy. annotations are (start_id, end_id, task, text).

    stats_sums (merged StatsAccumulator sums) are used when given; otherwise the statistics are
    computed by reading the frames of `segments` back from disk."""
    split_dir = Path(split_dir)
    segs = np.array(sorted((int(a), int(b)) for a, b in segments), dtype=np.int64).reshape(-1, 2)
    if len(segs) == 0:
        raise ValueError("segments must not be empty")
    if np.any(segs[:, 1] < segs[:, 0]):
        raise ValueError(f"segments must be inclusive (start <= end), got {segs.tolist()}")
    _atomic_npy(split_dir / "ep_start_end_ids.npy", segs)
    _atomic_npy(split_dir / "ep_lens.npy", segs[:, 1] - segs[:, 0] + 1)
    _atomic_npy(split_dir / "scene_info.npy", {scene_name: [int(segs[:, 0].min()), int(segs[:, 1].max())]})
    if stats_sums is None:
        acc = StatsAccumulator()
        for a, b in segs:
            for fid in range(a, b + 1):
                with np.load(frame_path(split_dir, fid)) as z:
                    for k in ("robot_obs", "scene_obs", "actions", "rel_actions"):
                        acc.add(k, z[k])
        stats_sums = acc.sums
    stats = {"robot_obs": _normalize_entry(stats_sums["robot_obs"]),
             "scene_obs": _normalize_entry(stats_sums["scene_obs"]),
             "act_min_bound": [float(x) for x in stats_sums["actions"]["min"]],
             "act_max_bound": [float(x) for x in stats_sums["actions"]["max"]]}
    atomic_write_bytes(split_dir / "statistics.yaml", yaml.safe_dump(stats, sort_keys=False).encode())
    texts = [a[3] for a in annotations]
    if embed_text is not None and texts:
        emb = np.asarray(embed_text(texts), dtype=np.float32)
        if emb.ndim != 2 or emb.shape[0] != len(texts):
            raise ValueError(f"embed_text must return (N, D) for N={len(texts)}, got {emb.shape}")
    else:
        emb = np.zeros((len(texts), EMB_DIM), dtype=np.float32)
    lang = {"language": {"ann": texts, "task": [a[2] for a in annotations], "emb": emb[:, None, :]},
            "info": {"indx": [(int(a[0]), int(a[1])) for a in annotations], "episodes": []}}
    _atomic_npy(split_dir / "lang_annotations" / "auto_lang_ann.npy", lang)
    return {"n_segments": len(segs), "n_frames": int((segs[:, 1] - segs[:, 0] + 1).sum()),
            "n_annotations": len(texts)}
