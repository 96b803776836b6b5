"""Frozen-encoder caches: a frozen encoder's output for every frame of a dataset, computed once.

A frozen goal encoder (CLIP ViT-B/16) or MDT-V's frozen token encoder sees the same dataset
frames at every training step of every trial; these caches compute each frame's output once
and training reads it back like any other array (docs/reference_impl.md, "Frozen CLIP cost per
step"). The encoder arrives as a callable, `embed(uint8 images (n, H, W, 3)) -> (n, ...)`, so
nothing here imports `models/`; the caller (platform/frozen.py) gets it from the policy.

Layout, beside the dataset's own memory-mapped cache (`<frame cache>_frozen/`), one folder per
camera and encoder fingerprint (weights hash + preprocessing, and the source frames):
    <camera>-<sha256[:16]>/embedding.npy     (N, *shape) float16; row r = frame frame_ids[r]
                           frame_ids.npy     (N,) int64, sorted
                           fingerprint.json  written last (build_cache_once)
Built under build_cache_once's lock and temp-folder rename, with a progress bar on stderr;
the next batch of frames is read in a thread while the current one is encoded (torch's own
threads run the encoder), so reading and encoding overlap.
"""

from __future__ import annotations

import hashlib
import json
import sys
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from . import keys as K
from .cache import build_cache_once

EMBED_KEYS = {"rgb_static": K.RGB_STATIC_EMBEDDING, "rgb_gripper": K.RGB_GRIPPER_EMBEDDING}
Embed = Callable[[np.ndarray], np.ndarray]  # uint8 (n, H, W, 3) -> (n, ...) float


def frame_source(reader) -> tuple[np.ndarray, Callable[[str, np.ndarray], np.ndarray]]:
    """(every frame id, read(camera, ids) -> uint8 images) of a reader that offers `read_frames`.

    CALVIN ids are the split's frame ids; LIBERO and LeRobot number their frames 0 .. N-1.
    """
    read = getattr(reader, "read_frames", None)
    if read is None:
        raise TypeError(f"{type(reader).__name__} has no read_frames(key, frame_ids): no frozen-encoder cache")
    ids = getattr(reader, "frame_ids", None)
    if ids is None:
        ids = np.arange(int(reader.num_frames), dtype=np.int64)
    return np.asarray(ids, dtype=np.int64), read


def embedding_root(reader) -> Path:
    """Where a reader's frozen caches live: beside its frame cache (`<cache>_frozen`)."""
    frame_cache = getattr(reader, "_cache", None)  # CALVIN's FrameCache
    base = getattr(frame_cache, "cache_dir", None) or getattr(reader, "_cache_path", None)
    if base is None:  # no frame cache (e.g. data.calvin.use_cache=false): under the dataset
        cfg = reader.cfg
        base = Path(cfg.path) / f".cache_{getattr(cfg, 'split', 'frames')}"
    base = Path(base)
    return base.parent / f"{base.name}_frozen"


def source_fingerprint(reader, camera: str, frame_ids: np.ndarray) -> dict:
    """What identifies the frames a cache encodes: the ids and the bytes of a spread of frames."""
    _, read = frame_source(reader)
    probe = frame_ids[np.linspace(0, len(frame_ids) - 1, num=min(8, len(frame_ids))).astype(int)]
    images = np.ascontiguousarray(read(camera, probe))
    return {
        "reader": type(reader).__name__,
        "camera": camera,
        "n_frames": int(len(frame_ids)),
        "frame_ids_sha256": hashlib.sha256(np.ascontiguousarray(frame_ids).tobytes()).hexdigest(),
        "image_shape": list(images.shape[1:]),
        "probe_sha256": hashlib.sha256(images.tobytes()).hexdigest(),
    }


class EmbeddingTable:
    """Read side of one built cache; the memory map opens lazily (pickles cheaply)."""

    def __init__(self, cache_dir: str | Path) -> None:
        self.cache_dir = Path(cache_dir)
        self.frame_ids = np.load(self.cache_dir / "frame_ids.npy")
        self._map: np.ndarray | None = None

    def __getstate__(self) -> dict:
        """Pickle without the memory map (DataLoader workers reopen it)."""
        return {**self.__dict__, "_map": None}

    @property
    def array(self) -> np.ndarray:
        """(N, *shape) float16 memory map."""
        if self._map is None:
            self._map = np.load(self.cache_dir / "embedding.npy", mmap_mode="r")
        return self._map

    def gather(self, frame_ids: np.ndarray) -> np.ndarray:
        """Rows of `frame_ids` (any shape) -> (*ids.shape, *shape) float16; KeyError if absent."""
        ids = np.asarray(frame_ids, dtype=np.int64)
        rows = np.searchsorted(self.frame_ids, ids.ravel())
        ok = (rows < len(self.frame_ids)) & (self.frame_ids[np.minimum(rows, len(self.frame_ids) - 1)] == ids.ravel())
        if not ok.all():
            raise KeyError(f"frame ids not in frozen cache {self.cache_dir}: {ids.ravel()[~ok][:5].tolist()}")
        uniq, inv = np.unique(rows, return_inverse=True)
        block = np.asarray(self.array[uniq])  # each needed row read once, in order
        return block[inv].reshape(ids.shape + block.shape[1:])

    def disk_bytes(self) -> int:
        """Bytes of the cache folder on disk."""
        return sum(p.stat().st_size for p in self.cache_dir.iterdir() if p.is_file())


def cache_dir_for(root: Path, camera: str, fingerprint: dict) -> Path:
    """The folder of one cache: camera and a hash of everything it depends on."""
    digest = hashlib.sha256(json.dumps(fingerprint, sort_keys=True).encode()).hexdigest()[:16]
    return Path(root) / f"{camera}-{digest}"


def build_embedding_cache(root: Path, camera: str, fingerprint: dict, frame_ids: np.ndarray,
                          read: Callable[[str, np.ndarray], np.ndarray], embed: Embed,
                          batch_size: int = 32, label: str = "", progress: bool = True) -> EmbeddingTable:
    """The cache of `embed` over `camera` at every frame id: reused if its fingerprint matches,
    else built (see the module docstring). `fingerprint` must name the encoder and the source."""
    ids = np.sort(np.asarray(frame_ids, dtype=np.int64))
    out_dir = cache_dir_for(root, camera, fingerprint)

    def build(tmp: Path) -> dict[str, list[int]]:
        return _build(tmp, ids, lambda batch: read(camera, batch), embed, batch_size,
                      label or f"{camera} {fingerprint.get('encoder', {}).get('encoder', '')}".strip(), progress)

    return EmbeddingTable(build_cache_once(out_dir, fingerprint, build))


def _build(tmp: Path, ids: np.ndarray, read: Callable[[np.ndarray], np.ndarray], embed: Embed,
           batch_size: int, label: str, progress: bool) -> dict[str, list[int]]:
    """Encode every frame in batches, reading the next batch while this one is encoded."""
    n = len(ids)
    chunks = [ids[i : i + batch_size] for i in range(0, n, batch_size)]
    bar = _ProgressBar(n, f"[frozen cache {label}]", progress)
    out: np.ndarray | None = None
    with ThreadPoolExecutor(1) as pool:
        pending = pool.submit(read, chunks[0]) if chunks else None
        row = 0
        for k in range(len(chunks)):
            images = pending.result()
            pending = pool.submit(read, chunks[k + 1]) if k + 1 < len(chunks) else None
            emb = np.asarray(embed(np.ascontiguousarray(images)), dtype=np.float16)
            if out is None:
                out = np.lib.format.open_memmap(tmp / "embedding.npy", mode="w+", dtype=np.float16,
                                                shape=(n, *emb.shape[1:]))
            out[row : row + len(emb)] = emb
            row += len(emb)
            bar.update(row)
    bar.close()
    if out is None:
        raise ValueError("a frozen-encoder cache needs at least one frame")
    shape = list(out.shape)
    out.flush()
    del out
    np.save(tmp / "frame_ids.npy", ids)
    return {"embedding": shape, "frame_ids": [n]}


class _ProgressBar:
    """A one-line text progress bar on stderr (frames done, rate, time left)."""

    def __init__(self, total: int, label: str, enabled: bool) -> None:
        self.total, self.label, self.enabled = total, label, enabled
        self.t0 = self.last = time.monotonic()

    def update(self, done: int) -> None:
        """Redraw at most twice a second, and at the end."""
        now = time.monotonic()
        if not self.enabled or (now - self.last < 0.5 and done < self.total):
            return
        self.last = now
        rate = done / max(now - self.t0, 1e-9)
        filled = int(30 * done / max(self.total, 1))
        eta = (self.total - done) / max(rate, 1e-9)
        sys.stderr.write(f"\r{self.label} [{'#' * filled}{'.' * (30 - filled)}] {done}/{self.total} frames, "
                         f"{rate:.1f} frames/s, {eta:.0f} s left ")
        sys.stderr.flush()

    def close(self) -> None:
        """End the bar's line with the total time."""
        if self.enabled:
            sys.stderr.write(f"\n{self.label} done in {time.monotonic() - self.t0:.1f} s\n")
            sys.stderr.flush()


class EmbeddedDataset:
    """A reader whose batches also carry cached frozen-encoder outputs: GOAL_EMBEDDING at the goal
    frames, and <camera>_embedding at the windows' current frames. Everything else is the reader's."""

    def __init__(self, reader, goal: EmbeddingTable | None = None,
                 obs: dict[str, EmbeddingTable] | None = None) -> None:
        self.reader = reader
        self.goal = goal
        self.obs = dict(obs or {})

    def __getattr__(self, name: str):
        """Everything not defined here is the wrapped reader's (len_vis, vis_start, cfg, ...)."""
        reader = self.__dict__.get("reader")
        if reader is None:  # during unpickling, before __dict__ is filled
            raise AttributeError(name)
        return getattr(reader, name)

    def __len__(self) -> int:
        return len(self.reader)

    def sample_batch(self, frame_ids: np.ndarray, rng: np.random.Generator,
                     lang_indices: np.ndarray | None = None) -> dict:
        """The reader's stacked Samples plus the cached embeddings (float16)."""
        out = self.reader.sample_batch(frame_ids, rng, lang_indices)
        if self.goal is not None:
            if K.GOAL_FRAME_ID not in out:
                raise KeyError(f"{type(self.reader).__name__}.sample_batch gives no {K.GOAL_FRAME_ID!r}: "
                               "no cached goal embeddings")
            out[K.GOAL_EMBEDDING] = self.goal.gather(out[K.GOAL_FRAME_ID])
        for camera, table in self.obs.items():
            out[EMBED_KEYS[camera]] = table.gather(out[K.FRAME_ID])
        return out

    def __repr__(self) -> str:
        tables = (["goal"] if self.goal is not None else []) + sorted(self.obs)
        return f"EmbeddedDataset({self.reader!r}, cached={tables})"


__all__ = [
    "EMBED_KEYS", "frame_source", "embedding_root", "source_fingerprint", "EmbeddingTable", "cache_dir_for",
    "build_embedding_cache", "EmbeddedDataset",
]
