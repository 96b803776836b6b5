"""Official calvin_env speed through our adapter: env steps/s the way evaluation steps it
(both cameras rendered once per executed 10-step chunk, on its last step: the only frame the
policy sees, platform/eval/workers.py `ChainWorker.run_chunk`), against rendering every step
(what the eval workers did before) and no rendering at all. Needs calvin_env (README,
Official CALVIN). Run from the repo root: python -m benchmarks.calvin_env_fps [--steps N] [--egl]"""

from __future__ import annotations

import argparse
import time

import numpy as np

from platform.calvin import sequences as CS
from platform.config.calvin import CalvinEnvConfig
from platform.envs.calvin_env import CalvinEnvAdapter


def steps_per_s(env: CalvinEnvAdapter, n: int, render_every: int) -> float:
    """Steps/s over n random relative actions from CALVIN's first eval state (0 = never render)."""
    env.reset(state={"symbolic": CS.get_sequence(0)[0]})
    rng = np.random.default_rng(0)
    acts = [np.r_[rng.uniform(-1, 1, 6), 1.0 if (i // 30) % 2 == 0 else -1.0] for i in range(n)]
    t = time.perf_counter()
    for i, a in enumerate(acts):
        env.step(a, render=render_every > 0 and (i + 1) % render_every == 0)
    return n / (time.perf_counter() - t)


def main() -> None:
    """Print steps/s of the three modes and their ratios to evaluation's own mode."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--egl", action="store_true", help="EGL renderer instead of TinyRenderer")
    args = ap.parse_args()
    t = time.perf_counter()
    env = CalvinEnvAdapter(CalvinEnvConfig(use_egl=args.egl))
    print(f"build: {time.perf_counter() - t:.2f} s (use_egl={args.egl})")
    base = steps_per_s(env, args.steps, 10)
    print(f"render the last step of each 10-step chunk (evaluation): {base:7.1f} steps/s")
    for label, every in (("render every step (evaluation before)", 1), ("no rendering", 0)):
        r = steps_per_s(env, args.steps, every)
        print(f"{label:<55}: {r:7.1f} steps/s  ratio {r / base:5.2f}x")


if __name__ == "__main__":
    main()
