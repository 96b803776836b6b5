"""What the command-line entry points share: config resolution with errors for people, and the
`--ray-address` / `--tracking-uri` options."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from platform import benchmarks
from platform.config import ConfigError, ExperimentConfig, load_config


def resolve(path: str | Path | None, overrides: list[str]) -> ExperimentConfig:
    """Load a config file with `--set` overrides and let its benchmark finalize it."""
    return benchmarks.finalize(load_config(path, overrides))


def cli_config(path: str | Path | None, overrides: list[str]) -> ExperimentConfig:
    """`resolve` for a CLI: on a config problem print it (no traceback) and exit with 2."""
    try:
        return resolve(path, overrides)
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None


def parse_seeds(text: str) -> tuple[int, ...]:
    """`--seeds 0,1,2` as a tuple of ints; a ConfigError naming the value otherwise."""
    try:
        seeds = tuple(int(s) for s in text.split(","))
    except ValueError:
        raise ConfigError(f"--seeds {text!r}: expected comma-separated ints") from None
    if not seeds:
        raise ConfigError(f"--seeds {text!r}: expected at least one seed")
    return seeds


def add_cluster_args(parser: argparse.ArgumentParser, what: str = "actors") -> None:
    """`--ray-address` and `--tracking-uri`."""
    parser.add_argument("--ray-address", help=f"join this Ray cluster for {what} (ray://head:10001, or auto)")
    parser.add_argument("--tracking-uri", help="MLflow tracking URI, e.g. http://mlflow:5000")


def apply_cluster_args(args: argparse.Namespace) -> list[str]:
    """Export `--ray-address` for init_ray (the checkout ships to workers via runtime_env);
    return the `--set` items `--tracking-uri` stands for."""
    if args.ray_address:
        os.environ["RAY_ADDRESS"] = args.ray_address
    return [f"tracking.uri={args.tracking_uri}"] if args.tracking_uri else []
