"""The one-time CALVIN frame-cache conversion, three ways on the same files, alternating in
this process: before (4 reader threads in the converting process, what every conversion did
until this benchmark), one process reading one frame after the other (what a conversion of
fewer than 2,000 frames per core does now), and --processes spawned processes (a larger one).
Prints frames/s, the ratios against before, and checks that every array comes out the same.

    python -m benchmarks.frame_cache [--split DIR] [--frames 6000] [--processes 2]
                                     [--threads 4] [--reps 2] [--compressed]

Without --split it writes a synthetic split in the official CALVIN layout (224 px static, 84
px gripper, depth and tactile too; tests/fixtures/calvin_official.py), stored or, with
--compressed, deflated like np.savez_compressed. With --split it converts the first --frames
files of that folder (e.g. a play-table collection, `data/playtable_*/training`). Each
repetition converts with all three, one after the other, into fresh temp folders; the page cache
is warm for both (the files are read once before timing).
"""

from __future__ import annotations

import argparse
import re
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from platform.data import cache as C


def _synthetic(root: Path, frames: int, compressed: bool) -> Path:
    """A synthetic official-layout split of `frames` frames; returns its training folder."""
    from tests.fixtures.calvin_official import write_official_calvin_split

    n_seg = max(1, frames // 500)
    seg = [frames // n_seg] * (n_seg - 1) + [frames - (frames // n_seg) * (n_seg - 1)]
    write_official_calvin_split(root, segment_lengths=seg, image_size=224, gripper_size=84,
                                tactile_size=(16, 12), n_lang=4, validation=False, compressed=compressed)
    return root / "training"


def _frames(split: Path, frames: int) -> tuple[np.ndarray, dict[int, Path]]:
    """The first `frames` frame ids of `split` and their files."""
    files = {int(re.search(r"(\d+)\.npz$", p.name).group(1)): p for p in split.glob("episode_*.npz")}
    ids = np.array(sorted(files)[:frames], dtype=np.int64)
    if len(ids) == 0:
        raise SystemExit(f"--split {split}: no episode_*.npz files")
    return ids, files


def before(ids: np.ndarray, files: dict[int, Path], out: Path, threads: int) -> None:
    """The conversion as it was: frames read by `threads` threads of this process, written to
    the memory maps here (platform/data/cache.py before the processes)."""
    from concurrent.futures import ThreadPoolExecutor

    first = C.load_frame(files[int(ids[0])], C.CACHE_KEYS)
    maps = {k: np.lib.format.open_memmap(out / f"{k}.npy", mode="w+", dtype=v.dtype, shape=(len(ids), *v.shape))
            for k, v in first.items()}
    def read(i: int) -> tuple[int, dict[str, np.ndarray]]:
        return i, C.load_frame(files[int(ids[i])], C.CACHE_KEYS)

    chunk = max(64, threads * 16)
    with ThreadPoolExecutor(threads) as pool:
        for lo in range(0, len(ids), chunk):
            for i, frame in pool.map(read, range(lo, min(len(ids), lo + chunk))):
                for k, v in frame.items():
                    maps[k][i] = v
    for m in maps.values():
        m.flush()
    np.save(out / "frame_ids.npy", ids)


def convert(ids: np.ndarray, files: dict[int, Path], out: Path, threads: int, processes: int) -> float:
    """Seconds to convert `ids` into `out`: processes 0 = before (`threads` reader threads),
    1 = platform's one-process path, N = platform's N spawned processes."""
    t0 = time.perf_counter()
    if processes == 0:
        before(ids, files, out, threads)
    else:  # the measured count, whatever conversion_processes would pick for this n
        C._build(out, ids, files.__getitem__, 10**12, processes, lambda _: None)
    return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> None:
    """Print frames/s of the three settings and their ratios to before (medians over repetitions)."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--split", type=Path, default=None)
    ap.add_argument("--frames", type=int, default=6000)
    ap.add_argument("--processes", type=int, default=2)
    ap.add_argument("--threads", type=int, default=4, help="reader threads of the path before")
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--compressed", action="store_true")
    args = ap.parse_args(argv)
    if args.processes > C.conversion_processes(10**12, args.processes):
        print(f"note: only {C.conversion_processes(10**12, args.processes)} usable cores; "
              f"{args.processes} processes share them")
    with tempfile.TemporaryDirectory() as td:
        td = Path(td)
        split = args.split or _synthetic(td / "calvin", args.frames, args.compressed)
        ids, files = _frames(split, args.frames)
        for i in ids:
            files[int(i)].read_bytes()  # warm the page cache for every setting
        settings = {"before": 0, "one": 1, "many": args.processes}
        times: dict[str, list[float]] = {name: [] for name in settings}
        ref = None
        for rep in range(args.reps):
            for name, procs in settings.items():
                out = td / f"out_{name}_{rep}"
                out.mkdir()
                times[name].append(convert(ids, files, out, args.threads, procs))
                arrays = {p.name: np.load(p) for p in sorted(out.glob("*.npy"))}
                if ref is None:
                    ref = arrays
                assert arrays.keys() == ref.keys() and all(np.array_equal(arrays[k], ref[k]) for k in ref), \
                    f"{name}: the cache differs from the first conversion"
                shutil.rmtree(out)
        n = len(ids)
        med = {name: statistics.median(t) for name, t in times.items()}
        mb = sum(v.nbytes for v in C.load_frame(files[int(ids[0])], C.CACHE_KEYS).values()) / 2**20
        print(f"{n} frames from {args.split or 'a synthetic official-layout split'} "
              f"({'deflated' if args.compressed else 'stored'} npz, {mb:.2f} MiB of cached keys per frame), "
              f"{args.reps} repetitions, medians:")
        rows = (("before", f"before: one process, {args.threads} reader threads"),
                ("one", "now, one process, one reader"), ("many", f"now, {args.processes} processes"))
        for name, label in rows:
            print(f"  {label:38s} {n / med[name]:6.0f} frames/s ({med[name]:5.1f} s)  "
                  f"x{med['before'] / med[name]:.2f} against before")
        print("  every array identical in every conversion: yes")


if __name__ == "__main__":
    main()
