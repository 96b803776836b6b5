"""glibc malloc keeping freed memory (train.malloc: keep) against its default, on the smoke
preset's training step (B=32+32, one thread, as a default-sweep trial trains).

    python -m benchmarks.malloc [--reps 3] [--steps 15] [--batch 32] [--threads 1]

An allocator policy belongs to a whole process and cannot be undone inside one, so each arm
runs in its own child process; the children alternate (keep, default, keep, ...) within this
one command, and it prints each arm's median step time over its children (each child: the
median of --steps steps after 3 warm-up steps), the CPU time the kernel and the process spent
per step (page faults are system time; on a shared VM, CPU time is steadier than wall time),
page faults per step and the ratio.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time

from benchmarks.mdt_speed import load_average


def child(arm: str, steps: int, batch: int, threads: int) -> dict:
    """Time `steps` smoke training steps in this process with the allocator of `arm`."""
    import torch

    from benchmarks.mdt_speed import train_step_fn
    from models.fastpath import keep_freed_memory
    from models.mdt.config import smoke_config

    torch.set_num_threads(threads)
    kept = keep_freed_memory() if arm == "keep" else False
    step = train_step_fn(smoke_config(), batch, torch.device("cpu"))
    for _ in range(3):
        step()
    times = []
    r0 = resource.getrusage(resource.RUSAGE_SELF)
    for _ in range(steps):
        t = time.perf_counter()
        step()
        times.append(time.perf_counter() - t)
    r1 = resource.getrusage(resource.RUSAGE_SELF)
    return {"arm": arm, "kept": kept, "step_s": statistics.median(times),
            "faults_per_step": (r1.ru_minflt - r0.ru_minflt) / steps,
            "user_s": (r1.ru_utime - r0.ru_utime) / steps, "sys_s": (r1.ru_stime - r0.ru_stime) / steps}


def main() -> None:
    """Alternate the two arms' child processes and print the comparison."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=3, help="child processes per arm")
    ap.add_argument("--steps", type=int, default=15)
    ap.add_argument("--batch", type=int, default=32, help="windows per dataset (B + B)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--child", choices=["keep", "default"], help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(child(args.child, args.steps, args.batch, args.threads)))
        return
    print(f"load average before: {load_average()}")
    runs: dict[str, list[dict]] = {"keep": [], "default": []}
    for _ in range(args.reps):
        for arm in runs:
            out = subprocess.run(
                [sys.executable, "-m", "benchmarks.malloc", "--child", arm, "--steps", str(args.steps),
                 "--batch", str(args.batch), "--threads", str(args.threads)],
                check=True, capture_output=True, text=True)
            runs[arm].append(json.loads(out.stdout.strip().splitlines()[-1]))
    if not runs["keep"][0]["kept"]:
        print("keep_freed_memory() did nothing here (not glibc): both arms ran the default")
    med = {arm: statistics.median(r["step_s"] for r in rs) for arm, rs in runs.items()}
    for arm, rs in runs.items():
        each = ", ".join(f"{1000 * r['step_s']:.0f}" for r in rs)
        faults = statistics.median(r["faults_per_step"] for r in rs)
        user, sys_ = (statistics.median(r[k] for r in rs) for k in ("user_s", "sys_s"))
        print(f"{arm:>7}: {1000 * med[arm]:6.0f} ms per step (children: {each}); CPU {1000 * user:.0f} ms user + "
              f"{1000 * sys_:.0f} ms system per step; {faults:.0f} page faults per step")
    print(f"keep vs default: x{med['default'] / med['keep']:.2f} training steps/s "
          f"(smoke, B={args.batch}+{args.batch}, {args.threads} thread(s))")
    print(f"load average after: {load_average()}")


if __name__ == "__main__":
    main()
