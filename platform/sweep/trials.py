"""Sweep trials: each resolved once by the driver, run by a Ray Tune function trainable.

The driver resolves every trial's config (`plan_trial`: base layers + the trial's params +
its seed + the trial's thread count, finalized by the benchmark) and writes the YAML to
`<sweep>/plans/<key>.yaml`; the trainable trains exactly that YAML and the MLflow callback
logs exactly that YAML, so params, artifact and training can never disagree. A trial whose
params only change sampling (`model.diffusion.sampler`, ...) evaluates one training run
shared with the other settings of its seed instead of training its own.
"""

from __future__ import annotations

import dataclasses
import fcntl
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from platform import benchmarks
from platform.config import ExperimentConfig, Layer, build_config, dump_yaml, from_yaml, nest
from platform.evaluate import eval_time_keys
from platform.files import atomic_write_text
from platform.sweep.spec import SweepSpec, grid_points, variant_settings


@dataclass(frozen=True)
class TrialPlan:
    """One training + evaluation of a sweep, resolved by the driver."""

    key: str  # the directory name under trials/ (and the MLflow child run's key)
    params: dict[str, Any]
    seed: int
    config_yaml: str  # what the trial trains and evaluates, and what MLflow logs
    train_key: str = ""  # sampling-only trials: the shared training run's directory under train/
    train_yaml: str = ""  # ... and its config


@dataclass(frozen=True)
class SweepContext:
    """What every trial of one sweep shares (passed with `tune.with_parameters`)."""

    sweep_dir: str


def fmt(v: Any) -> str:
    """A param value as it appears in names and tables."""
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def trial_key(params: dict[str, Any], seed: int) -> str:
    """A short, stable directory name for a trial."""
    parts = [f"{k.split('.')[-1]}={fmt(v)}" for k, v in params.items()]
    text = ",".join(parts) + f",seed={seed}"
    digest = hashlib.sha1(json.dumps([params, seed], sort_keys=True, default=str).encode()).hexdigest()[:6]
    safe = "".join(c if c.isalnum() or c in "=,._-" else "_" for c in text)
    return f"{safe[:80]}_{digest}"


def trial_config(base_layers: list[Layer], params: dict[str, Any], seed: int, source: str,
                 variants: dict[str, dict[str, dict[str, Any]]] | None = None) -> ExperimentConfig:
    """The resolved config of one setting and seed; a `variants` param applies its settings."""
    layers = list(base_layers)
    for key, value in params.items():
        if variants and key in variants:  # one variant = several keys set together
            for sub_key, sub_value in variants[key][value].items():
                layers.append((f"{source}: params.{key}.variants.{value}", nest(sub_key, sub_value)))
            continue
        layers.append((f"{source}: params.{key}", nest(key, value)))
    layers.append((f"{source}: search.seeds", {"seed": seed}))
    return benchmarks.finalize(build_config(layers))


def split_eval_time_params(params: dict[str, Any], model_cfg: Any) -> tuple[dict, dict]:
    """(params that need their own training run, params that only change sampling)."""
    keys = eval_time_keys(model_cfg)
    return ({k: v for k, v in params.items() if k not in keys},
            {k: v for k, v in params.items() if k in keys})


def shared_train_dir(sweep_dir: str | Path, params: dict[str, Any], model_cfg: Any, seed: int) -> Path:
    """Where the trials that differ only in sampling fields share one training run."""
    train_params, _ = split_eval_time_params(params, model_cfg)
    name = trial_key(train_params, seed) if train_params else f"base_seed{seed}"
    return Path(sweep_dir) / "train" / name


def plan_trial(spec: SweepSpec, base_layers: list[Layer], source: str, params: dict[str, Any],
               seed: int, key: str | None = None) -> TrialPlan:
    """Resolve one trial, once: its config (with the CPUs the trial reserves as torch threads
    when the base leaves threads at 0) and, for sampling-only params, the shared training's;
    with sequential evaluation it evaluates the first `round_chains` chains (with one seed,
    the whole `max_chains`)."""
    variants = variant_settings(spec)
    if spec.sequential.enabled:  # a trial evaluates the first round; the driver the rest
        # one seed per setting: every comparison runs to the cap ("cap: 1 seed"), so the trials
        # evaluate all of it themselves, side by side, instead of the driver's rounds in turn
        one_seed = len(spec.search.seeds) < 2
        field, chains = (("max_chains", spec.sequential.max_chains) if one_seed
                         else ("round_chains", spec.sequential.round_chains))
        base_layers = [*base_layers, (f"{source}: sequential.{field}", nest("eval.num_chains", chains))]
    cfg = trial_config(base_layers, params, seed, source, variants)
    if spec.sequential.enabled:
        check_sequential(cfg, source)
    if cfg.train.num_threads == 0:  # use the CPUs this trial (or each worker) reserved, at least one
        threads = max(1, int(trial_demand(cfg, spec.cpu_per_trial)["CPU"] / cfg.train.num_workers))
        cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, num_threads=threads))
    plan = TrialPlan(key or trial_key(params, seed), params, seed, dump_yaml(cfg))
    train_params, sampling = split_eval_time_params(params, cfg.model)
    if sampling:
        # a `variants` param always counts as a training param (its keys are set together)
        train_cfg = trial_config(base_layers, train_params, seed, source, variants)
        train_cfg = dataclasses.replace(train_cfg, train=cfg.train)  # same threads as the trial
        name = shared_train_dir("", params, cfg.model, seed).name
        plan = dataclasses.replace(plan, train_key=name, train_yaml=dump_yaml(train_cfg))
    return plan


# the protocols whose chain i is the same whatever the number of chains (eval.first_chain
# continues a run): CALVIN chains of the play table's generator (platform/eval/chains.py)
CHAIN_RANGE_PROTOCOLS = {"playtable": "playtable", "calvin_env": "official"}  # -> their auto sequences


def check_sequential(cfg: ExperimentConfig, source: str) -> None:
    """A ConfigError naming the sweep file unless later rounds can continue `cfg`'s chains:
    LIBERO's episodes take no chain range, and CALVIN's official list depends on its length."""
    from platform.config import ConfigError

    bench = benchmarks.eval_benchmark(cfg).name
    if bench not in CHAIN_RANGE_PROTOCOLS:
        raise ConfigError(f"{source}: sequential evaluation continues CALVIN chains in rounds; "
                          f"benchmark {bench!r} evaluates no chain range (set sequential: false)")
    mode = CHAIN_RANGE_PROTOCOLS[bench] if cfg.eval.sequences == "auto" else cfg.eval.sequences
    if mode != "playtable":
        raise ConfigError(f"{source}: sequential evaluation needs eval.sequences playtable (chain i "
                          f"the same in every round); {bench} evaluates {mode!r} ones, whose list "
                          "changes with its length (set sequential: false)")


# A data-parallel trial's own process only waits for its Ray Train gang, then evaluates: it
# reserves memory, not CPUs (Tune needs a non-empty bundle), for the gang's CPUs to stay free
DRIVER_MEMORY = 512 * 2**20


def trial_demand(cfg: ExperimentConfig, cpu_per_trial: float) -> dict[str, float]:
    """What a trial occupies while it trains: its CPUs, or (`train.num_workers` > 1) its gang."""
    if cfg.train.num_workers > 1:
        from platform.train_ray import gang_resources

        return {"CPU": 0.0, **gang_resources(cfg)}
    return {"CPU": float(cpu_per_trial)}


def trial_bundle(cfg: ExperimentConfig, cpu_per_trial: float) -> dict[str, float]:
    """The resources Tune reserves for a trial's own process.

    One process: `cpu_per_trial` CPUs. Data parallel: Ray Train V2 reserves the gang in its own
    placement group (one bundle per worker), which cannot nest inside the trial's: a trial
    bundle holding the gang's CPUs would leave the gang waiting for them forever
    (docs/environment.md, "Ray"). So the trial reserves only its driver, and the sweep runs no
    more trials at once than gangs fit (`max_concurrent`).
    """
    if cfg.train.num_workers > 1:
        return {"CPU": 0.0, "memory": float(DRIVER_MEMORY)}
    return {"CPU": float(cpu_per_trial)}


def trial_resources(config: dict, sweep_dir: str, cpu_per_trial: float) -> Any:
    """`tune.with_resources` callable: the PlacementGroupFactory of a trial's first plan."""
    from ray import tune

    plan = read_plan(sweep_dir, config["trial"]["runs"][0])
    return tune.PlacementGroupFactory([trial_bundle(from_yaml(plan.config_yaml), cpu_per_trial)])


def max_concurrent(cluster: dict[str, float], demands: list[dict[str, float]]) -> int:
    """How many trials of the largest demand fit at once into `cluster` (at least 1)."""
    fits = [int(cluster.get(k, 0.0) // v) for d in demands for k, v in d.items() if v > 0]
    return max(1, min(fits)) if fits else 1


def plan_trials(spec: SweepSpec, base_layers: list[Layer], source: str) -> list[TrialPlan]:
    """Every grid trial resolved (a bad value stops the sweep before anything runs). For an
    optuna search, which samples its params later, the ends of every range are checked
    instead and no plan is returned."""
    if spec.search.algorithm == "grid":
        return [plan_trial(spec, base_layers, source, params, seed)
                for params in grid_points(spec) for seed in spec.search.seeds]
    for key, dist in spec.params.items():
        kind, values = next(iter(dist.items()))
        for value in values if kind in ("choice", "grid") else values[:2]:
            if kind == "int":
                value = int(value)
            trial_config(base_layers, {key: value}, spec.search.seeds[0], source)
    return []


class ResultError(ValueError):
    """A trial's `result.json` that cannot be read (the message names the file)."""


def load_result_file(path: Path) -> dict:
    """A `result.json` as a dict; ResultError naming the file when it is not one (truncated)."""
    try:
        result = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ResultError(f"{path}: not a readable trial result ({type(err).__name__}: {err}); "
                          "expected the JSON object a finished trial writes (truncated copy?)") from err
    if not isinstance(result, dict):
        raise ResultError(f"{path}: a trial result is a JSON object, not {type(result).__name__}")
    return result


def finished_result(run_dir: Path) -> dict | None:
    """The result of a planned run that finished, or None when it has to run (again): no
    `result.json`, or one that cannot be read (a warning names it; the run then resumes from
    its checkpoint and writes a new one)."""
    path = Path(run_dir) / "result.json"
    if not path.is_file():
        return None
    try:
        return load_result_file(path)
    except ResultError as err:
        print(f"[sweep] warning: {err}; running this trial again (it resumes from its last "
              "checkpoint) to write a new one", flush=True)
        return None


def read_result(sweep_dir: str | Path, key: str) -> dict:
    """A planned run's `result.json` (ResultError naming it when unreadable); units a sweep of
    an earlier version did not store are recovered from the run's `eval.json` details."""
    run_dir = Path(sweep_dir) / "trials" / key
    result = load_result_file(run_dir / "result.json")
    if "units" not in result and (run_dir / "eval.json").is_file():
        plan = read_plan(sweep_dir, key)
        details = json.loads((run_dir / "eval.json").read_text()).get("details", [])
        result["units"] = benchmarks.units(from_yaml(plan.config_yaml), details)
    return result


def plan_path(sweep_dir: str | Path, key: str) -> Path:
    """Where the driver writes a trial's plan."""
    return Path(sweep_dir) / "plans" / f"{key}.yaml"


def write_plan(sweep_dir: str | Path, plan: TrialPlan) -> None:
    """Store a plan for the trainable and the MLflow callback (atomically)."""
    atomic_write_text(plan_path(sweep_dir, plan.key), yaml.safe_dump(dataclasses.asdict(plan), sort_keys=False))


def read_plan(sweep_dir: str | Path, key: str) -> TrialPlan:
    """A plan the driver wrote."""
    return TrialPlan(**yaml.safe_load(plan_path(sweep_dir, key).read_text()))


RUN_ID_FILE = "mlflow_run_id"  # a trial's MLflow run: the callback writes it before Tune starts the trainable


def run_trial(config: dict, ctx: SweepContext) -> None:
    """Ray Tune function trainable: train + evaluate the planned runs of one trial.

    `config["trial"]["runs"]` names the plans (one per seed of an optuna trial, one for a grid trial);
    an optuna trial's objective is the seed mean.
    """
    from ray import tune

    from platform.dashboard import system_metrics

    finals = []
    for key in config["trial"]["runs"]:
        plan = read_plan(ctx.sweep_dir, key)
        run_dir = Path(ctx.sweep_dir) / "trials" / plan.key

        def report(m: dict, s: int, rd: Path = run_dir) -> None:
            tune.report({**m, "step": s, "run_dir": str(rd), "done": False})

        id_file = run_dir / RUN_ID_FILE
        uri = from_yaml(plan.config_yaml, f"plans/{plan.key}.yaml").tracking.resolved_uri()
        with system_metrics(uri, id_file.read_text().strip() if id_file.is_file() else None):
            finals.append(_run_planned(plan, Path(ctx.sweep_dir), run_dir, report))
    final = {k: v for k, v in finals[-1].items() if k != "units"}  # the driver reads them from disk
    if len(finals) > 1:
        for key in finals[0]:
            vals = [f[key] for f in finals if isinstance(f.get(key), int | float)]
            if len(vals) == len(finals) and not isinstance(finals[0][key], bool):
                final[key] = sum(vals) / len(vals)
    final["done"] = True
    tune.report(final)


def _run_planned(plan: TrialPlan, sweep_dir: Path, run_dir: Path, on_metrics) -> dict:
    """One planned run: reuse its result if finished, else train (or share a training) and
    evaluate; the result is written atomically to `result.json`."""
    from platform.train import run_experiment

    done_file = run_dir / "result.json"
    finished = finished_result(run_dir)
    if finished is not None:
        print(f"[sweep] {run_dir.name}: already finished, reusing its result", flush=True)
        return finished
    cfg = from_yaml(plan.config_yaml, f"{run_dir}/config.yaml")
    if plan.train_yaml:
        return run_eval_time_trial(cfg, from_yaml(plan.train_yaml, f"train/{plan.train_key}/config.yaml"),
                                   sweep_dir / "train" / plan.train_key, run_dir, on_metrics)
    result = run_experiment(cfg, run_dir, resume=True, evaluate=True, on_metrics=on_metrics)
    final = {k: v for k, v in result["metrics"].items() if k != "details"}
    final.update(step=cfg.train.max_steps, run_dir=str(run_dir), checkpoint=result["checkpoint"],
                 units=benchmarks.units(cfg, result["metrics"]["details"]))
    atomic_write_text(done_file, json.dumps(final, indent=1))
    return final


def run_eval_time_trial(cfg: ExperimentConfig, train_cfg: ExperimentConfig, train_dir: Path,
                        run_dir: Path, on_metrics=None) -> dict:
    """A trial whose sampling params need no retraining: evaluate the shared checkpoint.

    The shared training run is trained once (or resumed) under a file lock, so concurrent
    trials sharing it wait for the first; then this trial's sampling fields are applied to the
    loaded policy (platform.evaluate.apply_eval_time_overrides).
    """
    from platform.evaluate import evaluate_checkpoint
    from platform.train import run_experiment

    train_dir.mkdir(parents=True, exist_ok=True)
    with open(train_dir / ".train.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            ckpt = run_experiment(train_cfg, train_dir, resume=True, evaluate=False,
                                  on_metrics=on_metrics)["checkpoint"]
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(run_dir / "config.yaml", dump_yaml(cfg))
    metrics = evaluate_checkpoint(ckpt, cfg, video_dir=run_dir / "videos")
    atomic_write_text(run_dir / "eval.json", json.dumps(metrics, indent=1))
    final = {k: v for k, v in metrics.items() if k != "details"}
    # "checkpoint" is left out on purpose: the callback would copy the shared one into every run
    final.update(step=cfg.train.max_steps, run_dir=str(run_dir), shared_checkpoint=str(ckpt),
                 units=benchmarks.units(cfg, metrics["details"]))
    atomic_write_text(run_dir / "result.json", json.dumps(final, indent=1))
    return final
