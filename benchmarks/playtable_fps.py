"""Play-table speed: env steps/s with rendering (small and CALVIN image sizes, primitive vs mesh
robot visuals) and collection frames/s. Run: python -m benchmarks.playtable_fps"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from platform.config.playtable import PlayTableConfig
from platform.envs.playtable.collector import collect_part
from platform.envs.playtable.env import PlayTableEnv


def steps_per_s(cfg: PlayTableConfig, n: int = 60, render: bool = True) -> float:
    """Env steps/s over n random-action steps (after a short warm-up)."""
    env = PlayTableEnv(cfg)
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    acts = [np.r_[rng.uniform(-1, 1, 6) * 0.3, 1.0 if (i // 15) % 2 else -1.0] for i in range(n + 5)]
    for a in acts[:5]:
        env.step(a, render=render)
    t = time.perf_counter()
    for a in acts[5:]:
        env.step(a, render=render)
    dt = time.perf_counter() - t
    env.close()
    return n / dt


def main() -> None:
    """Print the table of steps/s and the collection rate."""
    print(f"no rendering: {steps_per_s(PlayTableConfig(), 200, render=False):8.1f} steps/s")
    for s, g in ((96, 64), (200, 84)):
        mesh = steps_per_s(PlayTableConfig(image_size_static=s, image_size_gripper=g, simple_visuals=False))
        simple = steps_per_s(PlayTableConfig(image_size_static=s, image_size_gripper=g, simple_visuals=True))
        print(f"{s}/{g}: mesh visuals {mesh:6.1f} steps/s | simple visuals {simple:6.1f} steps/s | "
              f"ratio {simple / mesh:4.2f}x")
    for s, g in ((96, 64), (200, 84)):
        with tempfile.TemporaryDirectory() as d:
            r = collect_part(Path(d) / "training", PlayTableConfig(image_size_static=s, image_size_gripper=g),
                             seed=0, n_frames=300, start_frame_id=0)
        print(f"collection {s}/{g} simple visuals: {r.fps:6.1f} frames/s "
              f"({len(r.task_segments)} tasks completed / {r.n_attempted} attempted in {r.n_frames} frames)")


if __name__ == "__main__":
    main()
