"""A downloaded CALVIN split (task_D_D, task_ABC_D, task_ABCD_D, debug) as training data.

Policies trained on it are evaluated on CALVIN's official simulator by default
(`eval.benchmark: auto` -> calvin_env); `eval.benchmark: playtable` evaluates them on the
built-in table instead.
"""

from __future__ import annotations

import dataclasses

from platform.benchmarks.base import Benchmark, with_model_window
from platform.config import ConfigError, ExperimentConfig


def finalize(cfg: ExperimentConfig) -> ExperimentConfig:
    """The split root is required; the reader takes the model's chunk and foresight."""
    if not cfg.data.calvin.path:
        raise ConfigError("config: data.calvin.path must name a CALVIN split root for benchmark 'calvin'")
    calvin = with_model_window(cfg.data.calvin, cfg)
    return dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, calvin=calvin))


def dataset(cfg: ExperimentConfig):
    """The split's windows (memory-mapped cache built on first use)."""
    from platform.data.calvin import CalvinDataset

    return CalvinDataset(cfg.data.calvin)


BENCHMARK = Benchmark(
    name="calvin",
    summary="a downloaded CALVIN split in the official format",
    dataset=dataset,
    finalize=finalize,
    evaluated_by="calvin_env",
)
