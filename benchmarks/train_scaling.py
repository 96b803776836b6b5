"""Training samples/s at 1 and N data-parallel workers (Ray Train), printed with their ratio.

    python -m benchmarks.train_scaling [--workers 1 2] [--steps 20] [--warmup 3] [--batch 16]
                                       [--image 64] [--repeats 1] [--use-gpu] [--precision bf16-mixed]

Trains the MDT smoke preset on a synthetic split in the official CALVIN layout
(tests/fixtures/calvin_official.py) once per worker count, at the same global batch (each of N
workers takes 1/N of it), and times the steps after `--warmup` from rank 0's clock: one worker
trains in this process (the single-process path), N > 1 on a local Ray (or RAY_ADDRESS) with
gloo on the CPU, NCCL with `--use-gpu` (one GPU per worker). Start-up (Ray, worker processes,
imports) is left out of the figure; it is printed separately. CPU threads per worker default to
this machine's cores divided by the worker count, so every count uses the same cores. With
`--repeats R` the worker counts alternate R times (1, 2, 1, 2, ...) and the median is shown, so a
change in the machine's load hits both; the load average is printed with the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path


def run(workers: int, data: Path, out: Path, args: argparse.Namespace) -> dict:
    """Train once with `workers` workers; samples/s over the timed steps, and the wall time."""
    from platform.benchmarks import finalize
    from platform.config import load_config
    from platform.train import train

    size, threads = args.image, args.threads or max(1, (os.cpu_count() or 1) // workers)
    sets = [
        "data.benchmark=calvin", f"data.calvin.path={data}", f"model.image_size_static={size}",
        f"model.image_size_gripper={size}", f"model.mgf.image_size={size}", "model.mgf.patch_size=8",
        f"train.batch_vis={args.batch}", f"train.batch_lang={args.batch}", "train.log_every=1",
        f"train.max_steps={args.warmup + args.steps}", f"train.checkpoint_every={10**6}",
        f"train.num_workers={workers}", f"train.num_threads={0 if args.use_gpu else threads}",
        f"train.use_gpu={str(args.use_gpu).lower()}", f"train.precision={args.precision}",
        "train.accelerator=" + ("gpu" if args.use_gpu else "cpu"),
    ]
    if workers > 1:
        sets.append(f"train.resources_per_worker={{CPU: {0 if args.use_gpu else threads}}}")
    cfg = finalize(load_config("configs/playtable_smoke.yaml", sets))
    clock: dict[int, float] = {}
    run_dir = Path(tempfile.mkdtemp(dir=out, prefix=f"workers{workers}_"))
    t0 = time.time()
    train(cfg, run_dir, on_metrics=lambda m, s: clock.setdefault(int(s), time.time()))
    wall = time.time() - t0
    if workers > 1:  # rank 0's own clock: the driver sees the journal a little later
        lines = (run_dir / "ddp" / "metrics.jsonl").read_text().splitlines()
        clock = {r["step"]: r["ts"] / 1000 for r in map(json.loads, lines)}
    first, last = args.warmup, args.warmup + args.steps
    seconds = clock[last] - clock[first]
    samples = 2 * args.batch * (last - first)
    return {"workers": workers, "samples_per_s": samples / seconds, "timed_s": seconds,
            "wall_s": wall, "threads_per_worker": threads}


def main() -> None:
    """CLI entry point."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--steps", type=int, default=20, help="timed steps")
    ap.add_argument("--warmup", type=int, default=3, help="steps before the clock starts")
    ap.add_argument("--batch", type=int, default=16, help="global vis and lang batch, each")
    ap.add_argument("--image", type=int, default=64, help="camera image size (both cameras)")
    ap.add_argument("--threads", type=int, default=0, help="torch threads per worker (0: cores / workers)")
    ap.add_argument("--repeats", type=int, default=1, help="alternate the worker counts this often")
    ap.add_argument("--use-gpu", action="store_true", help="one GPU per worker (NCCL)")
    ap.add_argument("--precision", default="32-true", help="e.g. bf16-mixed on a GPU")
    args = ap.parse_args()
    if any(args.batch % n for n in args.workers):
        ap.error(f"--batch {args.batch} must divide by every worker count {args.workers}")
    from tests.fixtures.calvin_official import write_official_calvin_split

    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "calvin"
        write_official_calvin_split(data, image_size=args.image, gripper_size=args.image, validation=False)
        load0 = os.getloadavg()[0]
        runs = [run(n, data, Path(tmp), args) for _ in range(args.repeats) for n in args.workers]
        load1 = os.getloadavg()[0]
    results = []
    for n in args.workers:
        mine = sorted((r for r in runs if r["workers"] == n), key=lambda r: r["samples_per_s"])
        results.append({**mine[len(mine) // 2], "all_samples_per_s": [r["samples_per_s"] for r in mine]})
    device = "GPU" if args.use_gpu else f"CPU ({os.cpu_count()} cores)"
    print(f"\nMDT smoke, {args.image} px, global batch {args.batch}+{args.batch}, {args.steps} timed "
          f"steps after {args.warmup}, {device}, precision {args.precision}, median of "
          f"{args.repeats}; 1-min load average {load0:.1f} before, {load1:.1f} after")
    print("| workers | threads/worker | samples/s (median) | all runs | timed s | wall s (incl. start-up) |")
    print("|---|---|---|---|---|---|")
    for r in results:
        every = ", ".join(f"{v:.1f}" for v in r["all_samples_per_s"])
        print(f"| {r['workers']} | {r['threads_per_worker']} | {r['samples_per_s']:.1f} | {every} | "
              f"{r['timed_s']:.1f} | {r['wall_s']:.0f} |")
    base = results[0]
    for r in results[1:]:
        print(f"ratio {r['workers']} workers / {base['workers']} worker: "
              f"{r['samples_per_s'] / base['samples_per_s']:.2f}")
    print(json.dumps(results))


if __name__ == "__main__":
    main()
