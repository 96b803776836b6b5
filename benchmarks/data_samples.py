"""Samples/s of PlayBatchSampler.batch: memory-mapped cache vs one npz file per frame.

    python -m benchmarks.data_samples [--frames 3000] [--steps 20] [--image 200 --gripper 84]
                                      [--compressed]

Builds a synthetic split in the official CALVIN layout (tests/fixtures/calvin_official.py) in a
temp dir, then times both read paths in this process on the same steps.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from platform.config.calvin import CalvinDataConfig
from platform.data.batching import PlayBatchSampler
from platform.data.calvin import CalvinDataset
from tests.fixtures.calvin_official import write_official_calvin_split


def time_batches(sampler: PlayBatchSampler, steps: int) -> float:
    """Samples per second over `steps` batches (after one warm-up batch)."""
    sampler.batch(10**6)
    t0 = time.perf_counter()
    for step in range(steps):
        sampler.batch(step)
    dt = time.perf_counter() - t0
    return steps * (sampler.batch_vis + sampler.batch_lang) / dt


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=3000)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--image", type=int, default=96)
    ap.add_argument("--gripper", type=int, default=64)
    ap.add_argument("--batch", type=int, default=32, help="vis and lang batch size each")
    ap.add_argument("--compressed", action="store_true",
                    help="write the npz files with savez_compressed (zlib), as real dumps may be")
    args = ap.parse_args()
    n_seg = 3
    seg = [args.frames // n_seg] * (n_seg - 1) + [
        args.frames - (args.frames // n_seg) * (n_seg - 1)
    ]
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        write_official_calvin_split(
            Path(tmp),
            segment_lengths=seg,
            image_size=args.image,
            gripper_size=args.gripper,
            tactile_size=(16, 12),
            n_lang=max(4, args.frames // 100),
            validation=False,
            compressed=args.compressed,
        )
        print(
            f"wrote {args.frames} frames ({args.image}/{args.gripper} px) in {time.perf_counter() - t0:.1f} s"
        )
        t0 = time.perf_counter()
        cached = CalvinDataset(
            CalvinDataConfig(path=tmp, cache_progress_every=max(1, args.frames // 3))
        )
        print(f"one-time cache conversion: {time.perf_counter() - t0:.1f} s")
        raw = CalvinDataset(CalvinDataConfig(path=tmp, use_cache=False))
        rate_raw = time_batches(PlayBatchSampler(raw, args.batch, args.batch, seed=0), args.steps)
        rate_mm = time_batches(PlayBatchSampler(cached, args.batch, args.batch, seed=0), args.steps)
        print(f"batch {args.batch}+{args.batch}, {args.steps} steps, "
              f"{'compressed' if args.compressed else 'plain'} npz")
        print(f"  raw npz files : {rate_raw:10.0f} samples/s")
        print(f"  memmap cache  : {rate_mm:10.0f} samples/s")
        print(f"  ratio (cache / raw): {rate_mm / rate_raw:.1f}x")


if __name__ == "__main__":
    main()
