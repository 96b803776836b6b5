"""Collect a benchmark's dataset: `python -m platform.collect configs/<x>.yaml [--set ...]`.

For the built-in play table this runs the parallel collection (platform/benchmarks/playtable.py)
that `platform.train` would otherwise run on first use; benchmarks whose data is downloaded
have nothing to collect.
"""

from __future__ import annotations

import argparse
import sys

from platform import benchmarks
from platform.cli import cli_config


def main(argv: list[str] | None = None) -> int:
    """CLI entry point."""
    parser = argparse.ArgumentParser(prog="python -m platform.collect", description=__doc__)
    parser.add_argument("config")
    parser.add_argument("--set", dest="overrides", action="append", default=[])
    parser.add_argument("--serial", action="store_true", help="no Ray: parts one after another")
    args = parser.parse_args(argv)
    cfg = cli_config(args.config, args.overrides)
    path = benchmarks.prepare(cfg, parallel=not args.serial)
    print(path if path is not None else f"benchmark {cfg.data.benchmark!r} has nothing to collect")
    return 0


if __name__ == "__main__":
    sys.exit(main())
