"""LIBERO speed: env steps/s without rendering (the baseline) and with two 128 px cameras (LIBERO's
default and `fast_render`), soft-reset time, and evaluation rollouts/hour with 1 and 2 Ray workers.

Run: python -m benchmarks.libero_fps [--suite libero_object --task 0 --steps 60]
Rollouts use a random-chunk act_fn (no policy), so they time the simulator side of evaluation;
each runs `--rollout-steps` steps, and the full-length rate at the suite's step limit is derived
from the measured steps/s and reset time.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from platform.config.libero import LiberoEnvConfig
from platform.envs.libero import MAX_STEPS, LiberoEnv, canonical_suite


def env_speed(suite: str, task: int, cfg: LiberoEnvConfig, n: int) -> tuple[float, float]:
    """(steps/s over n random OSC actions, mean soft reset + init-state seconds)."""
    env = LiberoEnv(suite, task, cfg)
    try:
        env.reset(state={"init_index": 0})  # the first reset is a hard one: not timed
        t = time.perf_counter()
        for i in (1, 2):
            env.reset(state={"init_index": i})
        reset_s = (time.perf_counter() - t) / 2
        rng = np.random.default_rng(0)
        acts = rng.uniform(-1, 1, size=(n, 7))
        t = time.perf_counter()
        for a in acts:
            env.step(a)
        return n / (time.perf_counter() - t), reset_s
    finally:
        env.close()


def rollouts_per_hour(suite: str, task: int, workers: int, episodes: int, steps: int,
                      env_cfg: LiberoEnvConfig) -> dict:
    """The LIBERO protocol on `workers` Ray actors with a random act_fn; its metrics."""
    from platform.config.libero import LiberoEvalConfig
    from platform.eval.libero_protocol import run_libero

    def act_fn(obs: dict, texts: list[str], noise: np.ndarray) -> np.ndarray:
        return np.clip(noise * 0.3, -1, 1)

    cfg = LiberoEvalConfig(task_ids=(task,), rollouts_per_task=episodes, max_steps=steps,
                           env=env_cfg)
    out = run_libero(act_fn, (10, 7), suite, cfg, execute_steps=10, num_workers=workers, seed=0,
                     use_ray=True, progress=False)
    return out["metrics"]


def main() -> None:
    """Print steps/s with ratios against the no-render baseline, then rollouts/hour."""
    parser = argparse.ArgumentParser(prog="python -m benchmarks.libero_fps", description=__doc__)
    parser.add_argument("--suite", default="libero_object")
    parser.add_argument("--task", type=int, default=0)
    parser.add_argument("--steps", type=int, default=60, help="timed env steps per setting")
    parser.add_argument("--episodes", type=int, default=4, help="rollouts per Ray measurement")
    parser.add_argument("--rollout-steps", type=int, default=30)
    parser.add_argument("--no-ray", action="store_true", help="skip the rollouts/hour part")
    args = parser.parse_args()
    suite = canonical_suite(args.suite)
    base, reset_s = env_speed(suite, args.task, LiberoEnvConfig(render=False), args.steps * 3)
    print(f"{suite} task {args.task}: no rendering {base:6.1f} steps/s (baseline), "
          f"soft reset {reset_s:.2f} s", flush=True)
    rendered = {}
    for name, cfg in (("render 128 px x2", LiberoEnvConfig(render=True)),
                      ("render 128 px x2, fast_render", LiberoEnvConfig(render=True, fast_render=True))):
        rendered[name], _ = env_speed(suite, args.task, cfg, args.steps)
        print(f"{name:<32} {rendered[name]:6.2f} steps/s  ratio to no rendering "
              f"{rendered[name] / base:5.3f}x", flush=True)
    if args.no_ray:
        return
    from platform.cluster import init_ray

    init_ray()
    limit = MAX_STEPS[suite]
    one = None
    for workers in (1, 2):
        m = rollouts_per_hour(suite, args.task, workers, args.episodes, args.rollout_steps,
                              LiberoEnvConfig(render=True))
        sps = m["eval/env_steps"] / m["eval/wall_s"]
        one = one or m["eval/rollouts_per_hour"]
        full = 3600.0 / (limit / sps + reset_s / workers)  # sps sums over the workers
        print(f"{workers} Ray worker(s): {m['eval/rollouts_per_hour']:7.1f} rollouts/h of "
              f"{args.rollout_steps} steps ({sps:5.2f} env steps/s in all, ratio to 1 worker "
              f"{m['eval/rollouts_per_hour'] / one:4.2f}x); at the {limit}-step limit about "
              f"{full:5.1f} rollouts/h", flush=True)


if __name__ == "__main__":
    main()
