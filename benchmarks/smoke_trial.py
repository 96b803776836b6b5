"""One trial of the default sweep (configs/playtable_smoke.yaml: train, then CALVIN chains on the
play table), with today's defaults against the settings before the fast path, in this process.

    python -m benchmarks.smoke_trial [--steps 200] [--chains 20] [--reps 2] [--data-root data]
                                     [--settings defaults,before,envs4,lockstep]

"before": model.fast.precompute=false, train.fused_adamw=false and eval.pipeline_groups=1, the
defaults of the fast path that reach the smoke preset (its goal encoder is a trained ResNet,
so no frozen cache applies; channels_last was already on); "envs4": today's defaults with eval.envs_per_worker=4;
"lockstep": today's defaults with eval.pipeline_groups=1 (the actors and the policy wait on
each other, as before the groups took turns).
Settings alternate within each repetition (median of --reps); each trains from scratch in a
temp run dir on the same collected dataset (collected first if --data-root lacks it) and
evaluates through Ray actors, one torch thread, as a sweep trial does. The full sweep's wall
time is `python -m platform.sweep sweeps/mgf_mask.yaml` on a fresh clone (README, "Performance").
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from benchmarks.mdt_speed import load_average

SETTINGS = {
    "defaults": [],
    "before": ["model.fast.precompute=false", "train.fused_adamw=false", "eval.pipeline_groups=1"],
    "envs4": ["eval.envs_per_worker=4"],
    "lockstep": ["eval.pipeline_groups=1"],
}


def run_trial(extra: list[str], args: argparse.Namespace) -> tuple[float, float]:
    """(train seconds, eval seconds) of one trial with `extra` overrides."""
    from platform import benchmarks
    from platform.config import load_config
    from platform.evaluate import evaluate_checkpoint
    from platform.train import train

    sets = [f"data.root={args.data_root}", f"train.max_steps={args.steps}", f"eval.num_chains={args.chains}",
            "train.num_threads=1", f"train.checkpoint_every={args.steps}", f"train.log_every={args.steps}", *extra]
    cfg = benchmarks.finalize(load_config("configs/playtable_smoke.yaml", sets))
    benchmarks.prepare(cfg)
    with tempfile.TemporaryDirectory() as run_dir:
        t0 = time.perf_counter()
        ckpt = train(cfg, Path(run_dir))
        t1 = time.perf_counter()
        evaluate_checkpoint(ckpt, cfg)
        t2 = time.perf_counter()
    return t1 - t0, t2 - t1


def main() -> None:
    """Run the settings alternately and print their times and ratios against "before"."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--chains", type=int, default=20)
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--data-root", default="data")
    ap.add_argument("--settings", default=",".join(SETTINGS), help="comma-separated, 'before' always runs")
    args = ap.parse_args()
    names = ["before"] + [n for n in args.settings.split(",") if n and n != "before"]
    unknown = sorted(set(names) - set(SETTINGS))
    if unknown:
        ap.error(f"--settings: unknown {unknown}; known: {', '.join(SETTINGS)}")
    import torch

    torch.set_num_threads(1)
    print(f"== smoke trial: {args.steps} steps, {args.chains} chains; load average before: {load_average()} ==")
    times: dict[str, list[tuple[float, float]]] = {k: [] for k in names}
    for _ in range(args.reps):
        for name in names:
            times[name].append(run_trial(SETTINGS[name], args))
    med = {k: (statistics.median(t for t, _ in v), statistics.median(e for _, e in v)) for k, v in times.items()}
    tb, eb = med["before"]
    for name, (t, e) in med.items():
        print(f"{name:<9} train {t:7.1f} s  eval {e:7.1f} s  total {t + e:7.1f} s  "
              f"(before / this: train x{tb / t:.2f}, eval x{eb / e:.2f}, total x{(tb + eb) / (t + e):.2f})")
    print(f"load average after: {load_average()}")


if __name__ == "__main__":
    main()
