"""Memory-mapped caches of datasets (one-time conversion): the one way the project builds them.

CALVIN stores one `episode_XXXXXXX.npz` per frame; reading ~16 of them per training window is
what made the authors' loader disk-bound (docs/reference_impl.md, "Disk bandwidth (PR #8)"). We convert a
split once into one `.npy` per key (rows = frames sorted by id) and gather batches from
memory maps.

Layout of a cache directory (`build_cache_once`; the CALVIN frame cache and the LIBERO demo
cache both use it):
    <key>.npy                one array per key, written with open_memmap
    fingerprint.json         written last: what the cache was built from and every array's
                             shape; a directory without a matching one is not a cache
A CALVIN frame cache also holds frame_ids.npy ((N,) int64, sorted; row r holds frame
frame_ids[r]) and <key>.npy (N, ...) for key in CACHE_KEYS.

Builds go into a sibling temp directory under a lock and are renamed into place, so a crashed
build never leaves a directory at the cache path that looks valid.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import shutil
import sys
import time
import uuid
import zipfile
import zlib
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from .errors import DatasetError

CACHE_KEYS = ("rgb_static", "rgb_gripper", "rel_actions", "robot_obs", "scene_obs")
# vectors are stored as float32 whatever the npz holds (real dumps may be float64)
FLOAT_KEYS = ("rel_actions", "robot_obs", "scene_obs")
FINITE_KEYS = ("rel_actions", "robot_obs")  # what training reads as numbers: NaN here is fatal
# 2: fingerprint.json lists every array's shape (one format for every cache); 3: the source
# fingerprint holds a digest of every frame file's size and mtime, so an edited frame is seen
CACHE_VERSION = 3
FINGERPRINT_FILE = "fingerprint.json"


class CalvinFormatError(DatasetError):
    """A CALVIN-format file is missing something the reader needs (names file and key)."""


def check_finite(values: np.ndarray, where: str, key: str) -> None:
    """DatasetError naming `where` (a file, a demo) and `key` if any value is NaN or infinite."""
    values = np.asarray(values)
    if values.dtype.kind == "f" and not np.isfinite(values).all():
        bad = np.argwhere(~np.isfinite(values))
        raise DatasetError(f"{where}: key {key!r} holds {len(bad)} non-finite values (first at "
                           f"index {bad[0].tolist()}: {values[tuple(bad[0])]}); expected finite "
                           "numbers (training on them makes every loss NaN)")


def load_frame(path: Path, keys: Sequence[str]) -> dict[str, np.ndarray]:
    """Read `keys` of one per-frame npz; float vectors are cast to float32, and actions and
    proprio (FINITE_KEYS) must be finite."""
    if not path.is_file():
        raise FileNotFoundError(f"CALVIN frame file not found: {path}")
    try:
        npz = np.load(path, allow_pickle=False)
    except (zipfile.BadZipFile, EOFError, ValueError, OSError) as err:
        raise CalvinFormatError(f"{path}: not a readable npz file ({type(err).__name__}: {err}); "
                                f"expected a zip of .npy arrays with keys {list(keys)} "
                                "(truncated download or copy?)") from err
    with npz:
        out = {}
        for key in keys:
            if key not in npz.files:
                raise CalvinFormatError(f"{path}: missing key {key!r} (has {sorted(npz.files)})")
            try:
                value = npz[key]
            except (zipfile.BadZipFile, EOFError, ValueError, OSError, zlib.error) as err:
                raise CalvinFormatError(f"{path}: key {key!r} is corrupted ({type(err).__name__}: "
                                        f"{err}); expected a readable {key}.npy member") from err
            if key in FINITE_KEYS:
                check_finite(value, str(path), key)
            out[key] = value.astype(np.float32) if key in FLOAT_KEYS else value
        return out


def make_fingerprint(
    frame_ids: np.ndarray, ep_start_end_ids: np.ndarray, first_file: str, last_file: str,
    files_sha256: str = "",
) -> dict:
    """What identifies the source split: frame count, segments, first and last file names, and
    `files_sha256` (`files_digest` of the frame files: an edited frame changes it)."""
    segs = np.ascontiguousarray(ep_start_end_ids, dtype=np.int64)
    return {
        "version": CACHE_VERSION,
        "keys": list(CACHE_KEYS),
        "n_frames": int(len(frame_ids)),
        "ep_start_end_ids_sha256": hashlib.sha256(segs.tobytes()).hexdigest(),
        "ep_start_end_ids": segs.tolist(),
        "first_file": first_file,
        "last_file": last_file,
        "files_sha256": files_sha256,
    }


def files_digest(paths: Sequence[Path], workers: int = 8) -> str:
    """sha256 over every file's name, size and mtime (ns): one stat per file, no reading, so a
    frame rewritten in place (an edit, a re-download) is noticed even with the same name."""
    def stat(path: Path) -> str:
        try:
            st = os.stat(path)
        except FileNotFoundError:
            raise FileNotFoundError(f"CALVIN frame file not found: {path}") from None
        return f"{path.name}\t{st.st_size}\t{st.st_mtime_ns}\n"

    digest = hashlib.sha256()
    with ThreadPoolExecutor(max(1, workers)) as pool:  # stat waits on the disk, not the GIL
        for line in pool.map(stat, paths, chunksize=1024):
            digest.update(line.encode())
    return digest.hexdigest()


class FrameCache:
    """Read side of a built cache. Memory maps open lazily, so the object pickles cheaply
    (DataLoader workers reopen them after unpickling)."""

    def __init__(self, cache_dir: str | Path):
        self.cache_dir = Path(cache_dir)
        self.frame_ids = np.load(self.cache_dir / "frame_ids.npy")
        self._maps: dict[str, np.ndarray] = {}

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_maps"] = {}  # never pickle a memmap (it would copy the whole array)
        return state

    def array(self, key: str) -> np.ndarray:
        if key not in self._maps:
            self._maps[key] = np.load(self.cache_dir / f"{key}.npy", mmap_mode="r")
        return self._maps[key]

    def rows(self, frame_ids: np.ndarray) -> np.ndarray:
        frame_ids = np.asarray(frame_ids, dtype=np.int64)
        rows = np.searchsorted(self.frame_ids, frame_ids)
        bad = (rows >= len(self.frame_ids)) | (
            self.frame_ids[np.minimum(rows, len(self.frame_ids) - 1)] != frame_ids
        )
        if bad.any():
            raise KeyError(
                f"frame ids not in cache {self.cache_dir}: {frame_ids[bad][:5].tolist()}"
            )
        return rows

    def gather_rows(self, key: str, rows: np.ndarray) -> np.ndarray:
        """arr[rows] for any shape of `rows`, reading each needed row once, in sorted order."""
        rows = np.asarray(rows)
        uniq, inv = np.unique(rows.ravel(), return_inverse=True)
        block = np.asarray(self.array(key)[uniq])
        return block[inv].reshape(rows.shape + block.shape[1:])

    def gather(self, key: str, frame_ids: np.ndarray) -> np.ndarray:
        return self.gather_rows(key, self.rows(frame_ids))


def is_valid_cache(cache_dir: Path, fingerprint: dict) -> bool:
    """True when `cache_dir` holds a complete cache built from the source `fingerprint` names:
    its fingerprint.json matches and every array it lists opens with the recorded shape."""
    try:
        with open(cache_dir / FINGERPRINT_FILE) as f:
            stored = json.load(f)
        if stored.get("source") != fingerprint or not stored.get("arrays"):
            return False
        for key, shape in stored["arrays"].items():
            arr = np.load(cache_dir / f"{key}.npy", mmap_mode="r")  # raises if truncated
            if list(arr.shape) != shape:
                return False
        return True
    except (OSError, ValueError, KeyError, TypeError, AttributeError, json.JSONDecodeError):
        return False


def build_cache_once(cache_dir: str | Path, fingerprint: dict,
                     build: Callable[[Path], dict[str, list[int]]]) -> Path:
    """The memory-mapped cache at `cache_dir`: reused if it matches `fingerprint`, else built.

    `build(tmp)` writes one `<key>.npy` per array into the empty folder `tmp` and returns
    {key: full shape}. Concurrent callers (e.g. DDP ranks, parallel trials) serialise on
    `<cache_dir>.lock`, so one builds and the others reuse its result; the build goes into a
    sibling temp folder, `fingerprint.json` is written last, and the folder is renamed into
    place, so a crashed build never leaves a folder at `cache_dir` that looks valid.
    """
    cache_dir = Path(cache_dir)
    if is_valid_cache(cache_dir, fingerprint):
        return cache_dir
    try:
        cache_dir.parent.mkdir(parents=True, exist_ok=True)
        lock = open(cache_dir.parent / f".{cache_dir.name}.lock", "w")
    except OSError as e:
        raise OSError(
            f"cannot create the cache next to {cache_dir} ({e}); set cache_dir to a writable folder"
        ) from e
    with lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        if is_valid_cache(cache_dir, fingerprint):  # built by another process meanwhile
            return cache_dir
        _remove_stale_temp_dirs(cache_dir)
        tmp = cache_dir.parent / f".{cache_dir.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        try:
            tmp.mkdir(parents=True)
            arrays = build(tmp)
            with open(tmp / FINGERPRINT_FILE, "w") as f:  # last: marks the build complete
                json.dump({"source": fingerprint, "arrays": arrays}, f)
                f.flush()
                os.fsync(f.fileno())
            if cache_dir.exists():  # stale or invalid: move it aside first (rename is atomic)
                trash = cache_dir.parent / f".{cache_dir.name}.old-{uuid.uuid4().hex[:8]}"
                os.rename(cache_dir, trash)
                shutil.rmtree(trash, ignore_errors=True)
            os.rename(tmp, cache_dir)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)  # no-op after a successful rename
    return cache_dir


def open_or_build_cache(
    cache_dir: str | Path,
    fingerprint: dict,
    frame_ids: np.ndarray,
    path_of: Callable[[int], Path],
    *,
    progress_every: int = 10_000,
    workers: int = 4,
    log: Callable[[str], None] | None = None,
) -> FrameCache:
    """The frame cache of a CALVIN split: reused if it matches `fingerprint`, else converted
    from the per-frame npz files (build_cache_once)."""
    log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    ids = np.asarray(frame_ids, dtype=np.int64)
    procs = conversion_processes(len(ids), workers)
    return FrameCache(build_cache_once(
        cache_dir, fingerprint, lambda tmp: _build(tmp, ids, path_of, progress_every, procs, log)))


def _remove_stale_temp_dirs(cache_dir: Path) -> None:
    """Delete temp dirs of builds whose process is gone (killed before it could clean up)."""
    for tmp in cache_dir.parent.glob(f".{cache_dir.name}.tmp-*"):
        try:
            pid = int(tmp.name.rsplit(".tmp-", 1)[1].split("-")[0])
            os.kill(pid, 0)  # raises if no such process
        except ProcessLookupError:
            shutil.rmtree(tmp, ignore_errors=True)
        except (ValueError, PermissionError, IndexError):
            pass


FRAMES_PER_PROCESS = 2_000  # a conversion smaller than this per process is not worth a spawn (~0.5 s)


def conversion_processes(n: int, workers: int) -> int:
    """How many processes convert `n` frames: up to `workers`, no more than the usable cores,
    and at least FRAMES_PER_PROCESS frames each; 1 converts in this process."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    return max(1, min(int(workers), cores, n // FRAMES_PER_PROCESS))


def _build(
    tmp: Path,
    frame_ids: np.ndarray,
    path_of: Callable[[int], Path],
    progress_every: int,
    procs: int,
    log: Callable[[str], None],
) -> dict[str, list[int]]:
    """Convert the frames into one memory map per key with `procs` processes (1: in this one);
    returns the arrays' shapes.

    Reading an npz is mostly Python work that holds the GIL, so reader threads made it slower,
    for stored and for deflated npz alike (`python -m benchmarks.frame_cache`; README, "The
    frame-cache conversion"). A small conversion reads in this process,
    one frame after the other; a large one splits the rows over `conversion_processes` spawned
    processes, each writing its own rows of the same memory maps. The arrays are the same byte
    for byte either way (tested)."""
    n = len(frame_ids)
    first = load_frame(path_of(int(frame_ids[0])), CACHE_KEYS)
    shapes = {k: list(v.shape) for k, v in first.items()}
    per_frame = sum(v.nbytes for v in first.values())
    log(f"[calvin cache] converting {n} frames ({per_frame * n / 2**30:.2f} GiB) into {tmp.parent}"
        + (f" with {procs} processes" if procs > 1 else ""))
    for k, v in first.items():
        np.lib.format.open_memmap(tmp / f"{k}.npy", mode="w+", dtype=v.dtype, shape=(n, *v.shape)).flush()
    paths = [str(path_of(int(f))) for f in frame_ids]
    t0, done, shown = time.monotonic(), 0, 0

    def progress(count: int) -> None:
        nonlocal done, shown
        done += count
        if done // progress_every > shown // progress_every or done == n:
            shown = done
            rate = done / max(time.monotonic() - t0, 1e-9)
            log(f"[calvin cache] {done}/{n} frames ({rate:.0f} frames/s)")

    if procs == 1:
        for lo in range(0, n, 256):
            progress(_convert_rows(str(tmp), shapes, lo, paths[lo:lo + 256]))
    else:
        import multiprocessing
        from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

        # enough chunks to balance the processes and show progress, few enough to cost nothing
        step = max(256, min(4096, -(-n // (procs * 8))))
        # spawn, not fork: the caller may be a Ray worker or hold threads (Lightning, gRPC)
        with ProcessPoolExecutor(procs, mp_context=multiprocessing.get_context("spawn")) as pool:
            pending = {pool.submit(_convert_rows, str(tmp), shapes, lo, paths[lo:lo + step]): lo
                       for lo in range(0, n, step)}
            while pending:
                finished, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in finished:
                    del pending[fut]
                    if fut.exception() is not None:  # the first bad frame stops the build
                        for other in pending:
                            other.cancel()
                        raise fut.exception()
                    progress(fut.result())
    np.save(tmp / "frame_ids.npy", frame_ids)
    return {"frame_ids": [n], **{k: [n, *shape] for k, shape in shapes.items()}}


def _convert_rows(tmp: str, shapes: dict[str, list[int]], lo: int, paths: list[str]) -> int:
    """Read the frames `paths` into rows lo, lo+1, ... of the memory maps in `tmp` (opened
    r+, so concurrent processes each write their own rows); returns how many."""
    maps = {k: np.load(Path(tmp) / f"{k}.npy", mmap_mode="r+") for k in shapes}
    for i, path in enumerate(paths):
        for k, v in load_frame(Path(path), CACHE_KEYS).items():
            if list(v.shape) != shapes[k]:
                raise CalvinFormatError(f"{path}: key {k!r} has shape {v.shape}, first frame has "
                                        f"{tuple(shapes[k])}")
            maps[k][lo + i] = v
    for m in maps.values():
        m.flush()
    return len(paths)
