"""LIBERO: demonstrations in the official HDF5 layout, evaluated on the real simulator's suites."""

from __future__ import annotations

import dataclasses

from platform.benchmarks.base import Benchmark, Metrics, with_model_window
from platform.config import ConfigError, ExperimentConfig
from platform.eval.scheduler import ActFn
from platform.paths import resolve_path


def finalize(cfg: ExperimentConfig) -> ExperimentConfig:
    """Path required; chunk and foresight from the model; action-free reaches the model; the
    evaluated suite defaults to the data's."""
    lib = cfg.data.libero
    if not lib.path:
        raise ConfigError("config: data.libero.path must name LIBERO demo files for benchmark 'libero'")
    lib = with_model_window(dataclasses.replace(lib, path=str(resolve_path(lib.path))), cfg)
    model = cfg.model
    if lib.action_free:
        if not hasattr(model, "action_free"):
            raise ConfigError(f"config: data.libero.action_free needs a policy with an action-free "
                              f"mode (model.action_free); {cfg.policy!r} has none")
        model = dataclasses.replace(model, action_free=True)
    ev = cfg.eval
    if not ev.libero.suite and lib.suite:
        ev = dataclasses.replace(ev, libero=dataclasses.replace(ev.libero, suite=lib.suite))
    return dataclasses.replace(cfg, model=model, eval=ev, data=dataclasses.replace(cfg.data, libero=lib))


def dataset(cfg: ExperimentConfig):
    """All demonstration files below `data.libero.path`, with the sparse language split."""
    from platform.data.libero import LiberoDataset

    return LiberoDataset(cfg.data.libero)


def check(cfg: ExperimentConfig) -> str:
    """The suite to evaluate must be named; returns it."""
    suite = cfg.eval.libero.suite or cfg.data.libero.suite
    if not suite:
        raise ConfigError("config: eval.libero.suite (or data.libero.suite) must name the LIBERO suite")
    return suite


def evaluate(act_fn: ActFn, chunk_shape: tuple[int, int], cfg: ExperimentConfig, use_ray: bool) -> dict:
    """`rollouts_per_task` episodes per task of the suite from its fixed initial states; no
    episode is recorded (`eval.record_chains` applies to the chain protocols only)."""
    from platform.eval.libero_protocol import run_libero

    ev = cfg.eval
    suite = check(cfg)
    out = run_libero(act_fn, chunk_shape, suite, ev.libero, ev.execute_steps, ev.num_workers,
                     ev.seed, use_ray, ev.worker_cpus, ev.max_worker_restarts,
                     worker_threads=ev.worker_threads, envs_per_worker=ev.envs_per_worker,
                     pipeline_groups=ev.pipeline_groups)
    return {"metrics": out["metrics"], "details": out["episodes"], "suite": out["suite"]}


def metrics(cfg: ExperimentConfig) -> Metrics:
    """The suite's success rate (the mean over its tasks)."""
    return Metrics("eval/success_rate", ("eval/success_rate",))


def units(details: list[dict]) -> dict[str, list[float]]:
    """Per episode: whether it succeeded, for the suite and for its task (the suite's rate is
    the mean over tasks, which equals the mean over episodes: every task has the same count)."""
    out: dict[str, list[float]] = {"eval/success_rate": [float(d["success"]) for d in details]}
    for d in details:
        name = d.get("task") or f"task_{d['task_id']:02d}"
        out.setdefault(f"eval/task/{name}", []).append(float(d["success"]))
    return out


def report(result: dict) -> list[str]:
    """Success rate of the suite, then per task."""
    m = result["metrics"]
    lines = [f"[eval] {result['suite']} success rate {m['eval/success_rate']:.3f} "
             f"({m['eval/num_episodes']} episodes, {m['eval/wall_s']:.0f}s)"]
    for k in sorted(k for k in m if k.startswith("eval/task/")):
        lines.append(f"[eval]   {k[len('eval/task/'):]:<60} {m[k]:.2f} (n={m[k.replace('/task/', '/task_n/')]})")
    return lines


BENCHMARK = Benchmark(
    name="libero",
    summary="LIBERO HDF5 demonstrations and the real simulator's suites",
    dataset=dataset,
    finalize=finalize,
    evaluate=evaluate,
    check=check,
    metrics=metrics,
    report=report,
    units=units,
)
