"""What a benchmark entry holds (see platform/benchmarks/registry.py for the registry)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from platform.config import ExperimentConfig

# evaluate(act_fn, chunk_shape, cfg, use_ray) -> {"metrics": {name: number}, "details": [...]}
EvaluateFn = Callable[[Any, tuple[int, int], ExperimentConfig, bool], dict]


@dataclass(frozen=True)
class Metrics:
    """The metric names a benchmark's protocol reports."""

    primary: str  # what a sweep optimises by default and a table shows first
    table: tuple[str, ...]  # the columns of a results table, primary first
    mode: str = "max"  # whether higher (max) or lower (min) is better
    per_task: str = "eval/task/"  # prefix of per-task success rates ("" = none)
    counts: tuple[str, ...] = ()  # metrics whose units are counts, not successes (avg_len)


@dataclass(frozen=True)
class Benchmark:
    """One benchmark; see the module docstring. Every callable takes the resolved config."""

    name: str
    summary: str
    dataset: Callable[[ExperimentConfig], Any] | None = None  # a reader of the Sample contract
    prepare: Callable[[ExperimentConfig, bool], Path | None] | None = None  # (cfg, parallel)
    finalize: Callable[[ExperimentConfig], ExperimentConfig] | None = None
    evaluate: EvaluateFn | None = None
    check: Callable[[ExperimentConfig], object] | None = None  # run before evaluate builds anything
    metrics: Callable[[ExperimentConfig], Metrics] | None = None
    report: Callable[[dict], list[str]] | None = None  # printed lines of an `evaluate` result
    # the per-unit values (one per chain or episode) of each metric, from an evaluation's
    # `details`: what the statistics of every results table resample (platform/stats.py)
    units: Callable[[list[dict]], dict[str, list[float]]] | None = None
    evaluated_by: str = ""  # the benchmark whose protocol `eval.benchmark: auto` means ("": self)
    # extra typed config sections: {"data.<name>": dataclass, "eval.<name>": dataclass}
    sections: dict[str, type] = field(default_factory=dict)


def with_model_window(section: Any, cfg: ExperimentConfig) -> Any:
    """A reader section with the model's action chunk and MGF foresight (a policy without an
    MGF section, e.g. distill_d, keeps the reader's foresight)."""
    mgf = getattr(cfg.model, "mgf", None)
    return dataclasses.replace(section, action_chunk=cfg.model.action_chunk,
                               foresight=mgf.foresight if mgf is not None else section.foresight)
