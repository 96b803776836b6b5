"""The registry itself, and the built-in benchmarks: one line each at the bottom."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from platform.benchmarks import calvin, calvin_env, lerobot, libero, playtable
from platform.benchmarks.base import Benchmark, Metrics
from platform.config import ConfigError, DataConfig, EvalConfig, ExperimentConfig, suggest
from platform.config.sections import register_section, unregister_section

_REGISTRY: dict[str, Benchmark] = {}
_SECTION_OWNERS = {"data": DataConfig, "eval": EvalConfig}


def register(bench: Benchmark) -> Benchmark:
    """Add a benchmark (and its config sections) to the registry; returns it."""
    if bench.name in _REGISTRY and _REGISTRY[bench.name] is not bench:
        raise ValueError(f"benchmark {bench.name!r} is already registered")
    for dotted, cls in bench.sections.items():
        owner, _, name = dotted.partition(".")
        if owner not in _SECTION_OWNERS or not name or "." in name:
            raise ValueError(f"benchmark {bench.name!r}: section {dotted!r} must be 'data.<name>' "
                             f"or 'eval.<name>'")
        register_section(_SECTION_OWNERS[owner], name, cls)
    _REGISTRY[bench.name] = bench
    return bench


def unregister(name: str) -> None:
    """Remove a benchmark registered at run time, and its config sections."""
    bench = _REGISTRY.pop(name, None)
    for dotted in bench.sections if bench is not None else ():
        owner, _, section = dotted.partition(".")
        unregister_section(_SECTION_OWNERS[owner], section)


def names() -> list[str]:
    """The registered benchmarks' names."""
    return sorted(_REGISTRY)


def get(name: str) -> Benchmark:
    """The benchmark called `name`; ConfigError naming the registered ones otherwise."""
    if name not in _REGISTRY:
        raise ConfigError(f"config: unknown benchmark {name!r}{suggest(name, _REGISTRY)}")
    return _REGISTRY[name]


def _having(bench: Benchmark, part: str, key: str, what: str) -> Benchmark:
    """`bench` if it has `part` (e.g. a dataset), else a ConfigError naming those that do."""
    if getattr(bench, part) is None:
        having = [n for n in names() if getattr(_REGISTRY[n], part) is not None]
        raise ConfigError(f"config: {key} {bench.name!r} has no {what} "
                          f"(benchmarks with one: {', '.join(having)})")
    return bench


def data_benchmark(cfg: ExperimentConfig) -> Benchmark:
    """The benchmark `data.benchmark` names; it must have training data."""
    return _having(get(cfg.data.benchmark), "dataset", "data.benchmark", "training data")


def eval_benchmark(cfg: ExperimentConfig) -> Benchmark:
    """The benchmark whose protocol evaluates `cfg`: `eval.benchmark`, or with `auto` the one
    the data benchmark names (itself by default)."""
    name = cfg.eval.benchmark
    if name == "auto":
        data = data_benchmark(cfg)
        name = data.evaluated_by or data.name
    return _having(get(name), "evaluate", "eval.benchmark", "evaluation protocol")


def check_eval(cfg: ExperimentConfig) -> None:
    """What an evaluation of `cfg` needs, checked before any worker is built: the protocol's
    own `check` (e.g. its simulator), then the local weights the policy loads lazily."""
    bench = eval_benchmark(cfg)
    if bench.check is not None:
        bench.check(cfg)
    check_model_paths(cfg)


def check_model_paths(cfg: ExperimentConfig) -> None:
    """ConfigError for a frozen CLIP encoder without its local weights: the policy builds
    without them and would fail at its first prediction, after the simulators are up."""
    enc = getattr(cfg.model, "encoder", None)
    for key, user in (("clip_vision_path", "goal_encoder"), ("clip_text_path", "lang_encoder")):
        if getattr(enc, user, None) != "clip":
            continue
        path = getattr(enc, key, "")
        if not path or not Path(path).is_dir():
            raise ConfigError(
                f"model.encoder.{key}={path!r}: {'empty' if not path else 'no such directory'}, but "
                f"model.encoder.{user} is 'clip', which needs local CLIP weights (a transformers "
                f"save_pretrained directory); set --set model.encoder.{key}=DIR")


def finalize(cfg: ExperimentConfig) -> ExperimentConfig:
    """Fill the fields the data benchmark derives (reader chunk and foresight from the model,
    dataset paths, ...); also checks that `eval.benchmark` names a protocol."""
    bench = data_benchmark(cfg)
    out = bench.finalize(cfg) if bench.finalize is not None else cfg
    eval_benchmark(out)
    return out


def metrics(cfg: ExperimentConfig) -> Metrics:
    """The metric names of the protocol that evaluates `cfg`."""
    bench = eval_benchmark(cfg)
    return bench.metrics(cfg) if bench.metrics is not None else Metrics("eval/score", ("eval/score",))


def units(cfg: ExperimentConfig, details: list[dict]) -> dict[str, list[float]]:
    """The per-unit values (one per chain or episode) of every metric of an evaluation of
    `cfg`: what the statistics of every results table resample (platform/stats.py)."""
    bench = eval_benchmark(cfg)
    return bench.units(details) if bench.units is not None else {}


def prepare(cfg: ExperimentConfig, parallel: bool = True) -> Path | None:
    """Make sure the dataset `cfg` trains on exists (collect it if the benchmark can)."""
    bench = data_benchmark(cfg)
    return bench.prepare(cfg, parallel) if bench.prepare is not None else None


def dataset(cfg: ExperimentConfig) -> Any:
    """The reader of the training windows of `cfg` (the Sample contract)."""
    return data_benchmark(cfg).dataset(cfg)


register(playtable.BENCHMARK)  # built-in pybullet play table (collected here, CALVIN chains)
register(calvin.BENCHMARK)  # a downloaded CALVIN split (evaluated on calvin_env)
register(calvin_env.BENCHMARK)  # CALVIN chains on the official simulator
register(libero.BENCHMARK)  # LIBERO HDF5 demonstrations and suites
register(lerobot.BENCHMARK)  # a local LeRobot-format dataset (open-loop evaluation)
