"""Evaluation throughput: CALVIN chains/min on the play table as Ray workers are added, and one
batched forward per round for all environments against one forward per environment.

    python -m benchmarks.eval_throughput [--preset smoke|paper] [--workers 1,2] [--envs 1,4]
                                         [--groups 1,2] [--chains 16] [--max-steps 60] [--reps 3]
                                         [--threads 1]

The policy is an MDT of the preset with fixed random weights in this (driver) process, as
`platform.evaluate` runs it; the environments are Ray actors (platform/eval/workers.py), with
`--envs` environments each (platform/eval/multi_env.py), stepped in `--groups` turns
(eval.pipeline_groups; 1: the policy and the actors wait on each other). A random policy fails every first
instruction after `--max-steps` steps, so every chain costs the same work and chains/min is
comparable across settings. Settings alternate within each repetition (median of `--reps`),
so other load on a shared machine hits them alike.

Prints, per setting, chains/min and the scaling efficiency cpm(n) / (n cpm(1)) against one
worker with the same environments per worker (target >= 0.8 up to the core count), the
forwards per round (one, whatever the number of environments), and the ratio of the batched
forward to one forward per environment at the largest setting.
"""

from __future__ import annotations

import argparse
import os
import statistics

import numpy as np
import torch

from benchmarks.mdt_speed import load_average
from models.mdt.config import PRESETS
from models.mdt.policy import MDTPolicy
from platform.cluster import init_ray
from platform.config.playtable import PlayTableConfig
from platform.eval.chains import generate_chains
from platform.eval.multi_env import make_pool
from platform.eval.protocol import run_chains
from platform.eval.workers import WorkerPool
from platform.evaluate import PolicyRunner

TARGET_EFFICIENCY = 0.8


class Counting:
    """act_fn wrapper counting forwards and their rows; `per_env` runs one forward per row."""

    def __init__(self, runner: PolicyRunner, per_env: bool = False) -> None:
        self.runner, self.per_env = runner, per_env
        self.forwards, self.rounds, self.rows = 0, 0, 0

    def reset(self, rows: np.ndarray) -> None:
        self.runner.reset(rows)

    def __call__(self, obs: dict, texts: list[str], noise: np.ndarray) -> np.ndarray:
        self.rounds += 1
        self.rows += len(texts)
        if not self.per_env:
            self.forwards += 1
            return self.runner(obs, texts, noise)
        self.forwards += len(texts)
        return np.concatenate([self.runner({k: v[i : i + 1] for k, v in obs.items()}, texts[i : i + 1],
                                           noise[i : i + 1]) for i in range(len(texts))])


def _warm(pool: WorkerPool) -> None:
    """Wait until every actor has built its environments (kept out of the timing)."""
    WorkerPool.call(pool, [(a, "ping", ()) for a in range(len(pool.workers))])


def chains_per_min(runner: PolicyRunner, env: PlayTableConfig, workers: int, envs: int, n_chains: int,
                   max_steps: int, per_env: bool = False, groups: int = 2) -> tuple[float, Counting]:
    """Chains/min of one evaluation (a fresh pool, warmed up first) and its forward counts."""
    pool = make_pool(lambda: (env,), workers, envs, use_ray=True, worker_cpus=0.0, groups=groups)
    act = Counting(runner, per_env)
    try:
        _warm(pool)
        out = run_chains(generate_chains(n_chains, 5, seed=0), pool, act, runner.chunk_shape, lambda t: t,
                         max_steps, 10, seed=0, progress=False)
    finally:
        pool.close()
    return n_chains / out["metrics"]["eval/wall_s"] * 60.0, act


def main() -> None:
    """Parse arguments, run every setting `reps` times alternately, print the table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", choices=["smoke", "paper"], default="smoke")
    ap.add_argument("--workers", default="", help="comma-separated worker counts (default 1..cores)")
    ap.add_argument("--envs", default="1,4", help="comma-separated environments per worker")
    ap.add_argument("--groups", default="1,2", help="comma-separated eval.pipeline_groups")
    ap.add_argument("--chains", type=int, default=16)
    ap.add_argument("--max-steps", type=int, default=60)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1, help="torch threads of the driver's policy")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cores = os.cpu_count() or 1
    workers = [int(x) for x in args.workers.split(",")] if args.workers else list(range(1, cores + 1))
    envs = [int(x) for x in args.envs.split(",")]
    groups = [int(x) for x in args.groups.split(",")]
    cfg = PRESETS[args.preset]()
    torch.manual_seed(0)
    runner = PolicyRunner(MDTPolicy(cfg).eval())
    env = PlayTableConfig(image_size_static=cfg.image_size_static, image_size_gripper=cfg.image_size_gripper)
    init_ray(num_cpus=cores)
    print(f"== eval throughput: MDT {args.preset} in the driver ({args.threads} threads), play table "
          f"{cfg.image_size_static}/{cfg.image_size_gripper} px, {cores} cores, {args.chains} chains x "
          f"{args.max_steps} steps ==")
    print(f"load average before: {load_average()}")
    # a group is whole actors: with fewer actors than groups, the pool uses one group per actor
    settings = list(dict.fromkeys((w, k, min(g, w)) for k in envs for g in groups for w in workers))
    rates: dict[tuple[int, int, int], list[float]] = {s: [] for s in settings}
    counts: dict[tuple[int, int, int], Counting] = {}
    for _ in range(args.reps):
        for w, k, g in settings:
            cpm, act = chains_per_min(runner, env, w, k, args.chains, args.max_steps, groups=g)
            rates[(w, k, g)].append(cpm)
            counts[(w, k, g)] = act
    first = workers[0]
    for w, k, g in settings:
        base = statistics.median(rates[(first, k, min(g, first))]) / first
        cpm = statistics.median(rates[(w, k, g)])
        c = counts[(w, k, g)]
        eff = cpm / (w * base)
        ok = "" if w == first else f" (target >= {TARGET_EFFICIENCY}: {'met' if eff >= TARGET_EFFICIENCY else 'NOT met'})"
        print(f"workers {w} x {k} envs, {g} group(s): {cpm:7.1f} chains/min, efficiency {eff:.2f}{ok}; "
              f"{c.forwards / c.rounds:.2f} forwards per round, {c.rows / c.rounds:.1f} envs per forward")
    w, k = workers[-1], envs[-1]
    batched, unbatched = [], []
    for _ in range(args.reps):
        # one group: all w x k environments in one round, one forward against w x k forwards
        batched.append(chains_per_min(runner, env, w, k, args.chains, args.max_steps, groups=1)[0])
        cpm, act = chains_per_min(runner, env, w, k, args.chains, args.max_steps, per_env=True, groups=1)
        unbatched.append(cpm)
    print(f"workers {w} x {k} envs, 1 group, one forward per env: {statistics.median(unbatched):7.1f} chains/min "
          f"({act.forwards / act.rounds:.1f} forwards per round) -> batched / per-env "
          f"x{statistics.median(batched) / statistics.median(unbatched):.2f}")
    print(f"load average after: {load_average()}")
    best = max(rates, key=lambda s: statistics.median(rates[s]))
    default = (workers[-1], 1, min(2, workers[-1]))
    one = statistics.median(rates[default]) if default in rates else float("nan")
    print(f"most chains/min: {best[0]} workers x {best[1]} envs, {best[2]} group(s) "
          f"({statistics.median(rates[best]):.1f}); {workers[-1]} workers x 1 env, 2 groups (today's "
          f"default): {one:.1f}")


if __name__ == "__main__":
    main()
