"""The sweep file: plain data naming a base config, the metric, a search and the params.

Parsed strictly by the config loader (platform/config/loader.py), so an unknown key, a wrong
type or a bad value names the file and the key. The params are checked against the base
config later, when the driver resolves every trial (platform/sweep/trials.py).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from platform.config import ConfigError, merge, read_yaml

# "variants": named joint settings, {variants: {name: {dotted.key: value, ...}}}; grid only
DISTRIBUTIONS = ("grid", "choice", "uniform", "loguniform", "int", "variants")


@dataclass
class MetricSpec:
    """The metric a sweep optimises and reports first."""

    name: str = "eval/avg_len"
    mode: str = "max"

    def __post_init__(self) -> None:
        if self.mode not in ("max", "min"):
            raise ValueError(f"metric.mode must be 'max' or 'min', got {self.mode!r}")


@dataclass
class SearchSpec:
    """How trials are chosen."""

    algorithm: str = "grid"  # grid: every combination x seeds; optuna: TPE over ranges
    seeds: tuple[int, ...] = (0,)
    num_samples: int = 8  # optuna only: number of trials
    max_concurrent: int = 0  # 0: as many as the CPUs allow
    sampler_seed: int = 0  # optuna only

    def __post_init__(self) -> None:
        if self.algorithm not in ("grid", "optuna"):
            raise ValueError(f"search.algorithm must be 'grid' or 'optuna', got {self.algorithm!r}")
        if not self.seeds:
            raise ValueError("search.seeds must list at least one seed")
        if self.num_samples < 1:
            raise ValueError(f"search.num_samples must be >= 1, got {self.num_samples}")


@dataclass
class SequentialSpec:
    """Sequential evaluation (platform/eval/sequential.py): each trial first evaluates
    `round_chains` chains, then the settings whose comparisons are still open evaluate the
    next `round_chains`, up to `max_chains` per seed. Off: every trial evaluates eval.num_chains."""

    enabled: bool = False
    round_chains: int = 10
    max_chains: int = 50

    def __post_init__(self) -> None:
        if self.round_chains < 1:
            raise ValueError(f"sequential.round_chains must be >= 1, got {self.round_chains}")
        if self.max_chains < self.round_chains:
            raise ValueError(f"sequential.max_chains ({self.max_chains}) must be >= "
                             f"sequential.round_chains ({self.round_chains})")


@dataclass
class SweepSpec:
    """A parsed sweep file."""

    name: str
    base: str
    metric: MetricSpec = field(default_factory=MetricSpec)
    search: SearchSpec = field(default_factory=SearchSpec)
    params: dict[str, dict[str, Any]] = field(default_factory=dict)
    cpu_per_trial: float = 1.0
    max_failures: int = 2
    description: str = ""
    # the setting every other is compared against, {param key: value} (a variant's name for a
    # variants param); empty: the setting whose values the base config has (the paper's
    # choice, e.g. mask 0.75), else the first listed
    reference: dict[str, Any] = field(default_factory=dict)
    sequential: SequentialSpec = field(default_factory=SequentialSpec)  # absent or false: off


def load_sweep(path: str | Path) -> SweepSpec:
    """Parse and validate a sweep file (not yet its params against the base config)."""
    source = str(path)
    data = read_yaml(path)
    for required in ("name", "base"):
        if required not in data:
            raise ConfigError(f"{source}: missing key '{required}'")
    data = {**data, "params": data.get("params") or {}}
    if not isinstance(data["params"], dict):
        raise ConfigError(f"{source}: key 'params' expects a mapping of dotted config keys")
    data = {**data, "sequential": _sequential_section(data.get("sequential"), source)}
    spec = merge(SweepSpec(name="", base=""), data, source)
    if spec.sequential.enabled and spec.search.algorithm != "grid":
        raise ConfigError(f"{source}: sequential evaluation needs search.algorithm grid (an optuna "
                          f"trial's objective is its first evaluation), got {spec.search.algorithm!r}")
    _check_params(spec, source)
    unknown = [k for k in spec.reference if k not in spec.params]
    if unknown:
        raise ConfigError(f"{source}: reference key {unknown[0]!r} is not a swept param "
                          f"(params: {', '.join(spec.params)})")
    return spec


def _sequential_section(value: Any, source: str) -> dict:
    """The `sequential` key as SequentialSpec's fields: absent, null or false is off; a
    mapping of round_chains and max_chains is on."""
    if value is None or value is False:
        return {"enabled": False}
    if not isinstance(value, dict) or "enabled" in value:
        raise ConfigError(f"{source}: key 'sequential' expects false or a mapping "
                          f"{{round_chains: N, max_chains: M}}, got {value!r}")
    missing = [k for k in ("round_chains", "max_chains") if k not in value]
    if missing:
        raise ConfigError(f"{source}: sequential.{missing[0]} is missing "
                          "(sequential: {round_chains: N, max_chains: M})")
    return {**value, "enabled": True}


def _check_params(spec: SweepSpec, source: str) -> None:
    params = spec.params
    for key, dist in params.items():
        if not isinstance(dist, dict) or len(dist) != 1 or next(iter(dist)) not in DISTRIBUTIONS:
            raise ConfigError(
                f"{source}: params.{key} must be one of "
                + ", ".join(f"{{{d}: ...}}" for d in DISTRIBUTIONS) + f", got {dist!r}"
            )
        kind, values = next(iter(dist.items()))
        if kind == "variants" and (
            not isinstance(values, dict) or not values
            or not all(isinstance(v, dict) and v and all(isinstance(k, str) for k in v) for v in values.values())
        ):
            raise ConfigError(f"{source}: params.{key}.variants needs a mapping of names to "
                              f"non-empty mappings of dotted config keys, got {values!r}")
        if kind in ("grid", "choice") and (not isinstance(values, list) or not values):
            raise ConfigError(f"{source}: params.{key}.{kind} needs a non-empty list")
        if kind in ("uniform", "loguniform", "int") and (
            not isinstance(values, list) or len(values) != 2 or not values[0] < values[1]
        ):
            raise ConfigError(f"{source}: params.{key}.{kind} needs [low, high] with low < high")
        if kind == "loguniform" and values[0] <= 0:
            raise ConfigError(f"{source}: params.{key}.loguniform needs low > 0")
    if spec.search.algorithm == "grid":
        bad = [k for k, d in params.items() if next(iter(d)) not in ("grid", "variants")]
        if bad:
            raise ConfigError(f"{source}: search.algorithm grid takes only {{grid: [...]}} params; "
                              f"{bad[0]} is {params[bad[0]]!r} (use algorithm: optuna)")
    elif any(next(iter(d)) == "variants" for d in params.values()):
        raise ConfigError(f"{source}: {{variants: ...}} params need search.algorithm grid")


def short_names(keys: list[str]) -> dict[str, str]:
    """Each dotted key's shortest unambiguous suffix, without a trailing `enabled`:
    `model.cla.enabled`, `model.mgf.enabled` -> `cla`, `mgf`; `model.mgf.mask_ratio` -> `mask_ratio`."""
    stems = {k: [p for p in k.split(".")] for k in keys}
    for k, parts in stems.items():
        if len(parts) > 1 and parts[-1] == "enabled":
            stems[k] = parts[:-1]
    out = {}
    for k, parts in stems.items():
        for n in range(1, len(parts) + 1):
            name = ".".join(parts[-n:])
            if all(".".join(o[-n:]) != name for other, o in stems.items() if other != k):
                break
        out[k] = name
    return out


def format_value(v: Any) -> str:
    """A param value as it appears in names and tables (`on`/`off` for booleans)."""
    if isinstance(v, bool):
        return "on" if v else "off"
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def setting_label(setting: dict[str, Any], keys: list[str] | None = None) -> str:
    """`cla=off,mgf=on` from a setting's values (`keys`: the sweep's params, for the short
    names); `base` when nothing is swept."""
    names = short_names(list(keys) if keys is not None else list(setting))
    return ",".join(f"{names.get(k, k)}={format_value(v)}" for k, v in setting.items()) or "base"


def grid_points(spec: SweepSpec) -> list[dict[str, Any]]:
    """Every combination of the grid params (in file order)."""
    keys = list(spec.params)
    values = [spec.params[k]["grid"] if "grid" in spec.params[k] else list(spec.params[k]["variants"])
              for k in keys]
    return [dict(zip(keys, combo, strict=True)) for combo in itertools.product(*values)]


def variant_settings(spec: SweepSpec) -> dict[str, dict[str, dict[str, Any]]]:
    """{param key: {variant name: {dotted config key: value}}} of the sweep's `variants` params."""
    return {k: d["variants"] for k, d in spec.params.items() if "variants" in d}
