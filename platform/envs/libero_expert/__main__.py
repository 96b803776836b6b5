"""CLI: `python -m platform.envs.libero_expert --suite ... --out ...` (see the package docstring)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

import platform.envs.libero_expert as libero_expert
from platform.config.libero import LiberoEnvConfig
from platform.envs.libero_expert.recorder import generate


def main(argv: list[str] | None = None) -> int:
    """CLI entry point."""
    parser = argparse.ArgumentParser(prog="python -m platform.envs.libero_expert",
                                     description=libero_expert.__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suite", required=True)
    parser.add_argument("--out", default=None, help="root folder for <suite>/<task>_demo.hdf5")
    parser.add_argument("--tasks", type=int, nargs="*", default=None)
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--no-render", action="store_true", help="state only (no images stored)")
    parser.add_argument("--report", default=None, help="write the per-task success JSON here")
    parser.add_argument("--image-size", type=int, default=LiberoEnvConfig.image_size,
                        help="camera size in px (LIBERO's datasets: 128; smaller renders faster)")
    parser.add_argument("--fast-render", action="store_true", help="LiberoEnvConfig.fast_render")
    args = parser.parse_args(argv)
    env_cfg = LiberoEnvConfig(render=not args.no_render, image_size=args.image_size,
                              fast_render=args.fast_render)
    report = generate(args.suite, args.tasks, args.episodes,
                      Path(args.out) if args.out else None, render=not args.no_render, env_cfg=env_cfg)
    rates = [r["success_rate"] for r in report.values()]
    print(f"[expert] mean success {np.mean(rates):.3f} over {len(rates)} tasks", flush=True)
    if args.report:
        from platform.files import atomic_write_text

        atomic_write_text(Path(args.report), json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
