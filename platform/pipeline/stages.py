"""The executors of the pipeline's stage kinds: each takes the runner, the stage, its
fingerprint and its MLflow run, and returns what the stage records in `stage.json`."""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
from pathlib import Path
from typing import Any

from platform import benchmarks
from platform.config import ConfigError, ExperimentConfig, build_config, dump_yaml, from_yaml
from platform.files import atomic_write_text
from platform.paths import resolve_path
from platform.pipeline.fingerprint import config_digest, digest
from platform.pipeline.spec import StageResult, StageSpec, refs


def stage_metrics(runner: Any, names: list[str]) -> benchmarks.Metrics:
    """The metric names of the benchmark that evaluates the first train stage among `names`
    (an evaluate stage counts through the train stage it evaluates)."""
    for name in names:
        stage = runner.spec.stage(name)
        while stage.kind == "evaluate":
            stage = runner.spec.stage(stage.inputs["checkpoint"].split(".")[0])
        if stage.kind == "train":
            cfg = next(iter(runner.train_configs(stage).values()))
            return benchmarks.metrics(cfg)
    raise ConfigError(f"{runner.spec.source}: stages {names} include no train stage to take the "
                      f"metric names from; give the stage 'metrics'")


def run_train(runner: Any, stage: StageSpec, fp: str, stage_run: str) -> StageResult:
    """Train (and evaluate) every seed of the stage, each an MLflow run nested under the stage's;
    with `resources` each seed is a Ray task."""
    from platform.tracking import log_run_record

    force_fresh = stage.name in runner.forced
    cfgs = runner.train_configs(stage)
    evaluate = bool(stage.params.get("evaluate", True))
    resources = stage.params.get("resources")  # e.g. {num_gpus: 1}: each seed is a Ray task
    checkpoints, metrics, units, seed_runs, pending = {}, {}, {}, {}, {}
    for seed, cfg in cfgs.items():
        # Keyed by what the seed computes, so an interrupted stage finds its checkpoints
        # again, and a changed config or commit starts a new directory.
        run_dir = runner.stage_dir(stage.name) / digest([config_digest(cfg), runner.code]) / f"seed{seed}"
        if force_fresh and run_dir.exists():
            shutil.rmtree(run_dir)
        run_id = runner.tracker.start_run(f"{stage.name}-seed{seed}", parent_run_id=stage_run,
                                        tags=runner.seed_tags(stage, seed, cfg))
        log_run_record(runner.tracker, run_id, dump_yaml(cfg))
        seed_runs[f"seed{seed}"] = run_id
        if resources:
            pending[seed] = (cfg, run_dir, run_id)
            continue
        try:
            result = train_seed(cfg, run_dir, evaluate, runner.tracker, run_id)
        except BaseException:
            runner.tracker.end_run(run_id, "FAILED")
            raise
        runner.tracker.end_run(run_id)
        checkpoints[f"seed{seed}"] = result["checkpoint"]
        metrics[f"seed{seed}"] = result.get("metrics", {})
        units[f"seed{seed}"] = result.get("units", {})
    if pending:
        for seed, result in _train_on_ray(runner, pending, evaluate, resources).items():
            checkpoints[f"seed{seed}"] = result["checkpoint"]
            metrics[f"seed{seed}"] = result.get("metrics", {})
            units[f"seed{seed}"] = result.get("units", {})
    return StageResult(fp, {"checkpoint": checkpoints, "metrics": metrics, "units": units},
                       seed_runs=seed_runs)


def _train_on_ray(runner: Any, pending: dict, evaluate: bool, resources: dict) -> dict[int, dict]:
    """Train seeds in parallel as Ray tasks (on the cluster of --ray-address, if given)."""
    import ray

    from platform.cluster import init_ray

    init_ray(runner.ray_address)
    for cfg, _, _ in pending.values():  # once, here: parallel seeds would race to collect it
        benchmarks.prepare(cfg)
    experiment = runner.tracker.client.get_experiment(runner.tracker.experiment_id).name
    task = ray.remote(max_retries=0, **resources)(train_seed_task)
    refs = {seed: task.remote(dump_yaml(cfg), str(run_dir), evaluate, runner.tracker.uri, experiment, run_id)
            for seed, (cfg, run_dir, run_id) in pending.items()}
    results, error = {}, None
    for seed, ref in refs.items():
        run_id = pending[seed][2]
        try:
            results[seed] = ray.get(ref)
            runner.tracker.end_run(run_id)
        except Exception as err:  # keep collecting the other seeds, then fail the stage
            runner.tracker.end_run(run_id, "FAILED")
            error = error or err
    if error is not None:
        raise error
    return results


def run_evaluate(runner: Any, stage: StageSpec, fp: str, stage_run: str) -> StageResult:
    """Evaluate each seed's checkpoint of an earlier train stage (with this stage's `set`)."""
    from platform.evaluate import evaluate_checkpoint

    ckpts = runner.input(stage.inputs["checkpoint"])
    ckpts = ckpts if isinstance(ckpts, dict) else {"seed0": ckpts}
    metrics, units, seed_runs = {}, {}, {}
    for key, ckpt in ckpts.items():
        cfg = benchmarks.finalize(build_config(runner.layers(stage, Path(ckpt) / "config.yaml")))
        seed = int(key.removeprefix("seed"))
        run_id = runner.tracker.start_run(f"{stage.name}-{key}", parent_run_id=stage_run,
                                        tags=runner.seed_tags(stage, seed, cfg))
        full = evaluate_checkpoint(ckpt, cfg)
        result = {k: v for k, v in full.items() if k != "details"}
        runner.tracker.log_metrics(run_id, result, cfg.train.max_steps)
        runner.tracker.end_run(run_id)
        metrics[key], seed_runs[key] = result, run_id
        units[key] = benchmarks.units(cfg, full["details"])
    path = runner.stage_dir(stage.name) / "metrics.json"
    atomic_write_text(path, json.dumps(metrics, indent=1))
    return StageResult(fp, {"metrics": metrics, "units": units}, seed_runs=seed_runs)


def run_sweep_stage(runner: Any, stage: StageSpec, fp: str, stage_run: str) -> StageResult:
    """Run a sweep file; the sweep's parent run becomes a child of the stage's run."""
    from platform.sweep.driver import run_sweep
    from platform.sweep.spec import load_sweep
    from platform.sweep.trials import plan_trials
    from platform.tracking import PARENT_TAG

    sweep = load_sweep(resolve_path(stage.params["sweep"]))
    if stage.params.get("seeds"):
        sweep = dataclasses.replace(sweep, search=dataclasses.replace(
            sweep.search, seeds=tuple(stage.params["seeds"])))
    base = stage.params.get("base") or sweep.base
    base_layers = runner.layers(stage, base)
    base_cfg = benchmarks.finalize(build_config(base_layers))
    plans = plan_trials(sweep, base_layers, stage.params["sweep"])
    sweep_dir = runner.stage_dir(stage.name) / fp
    out = run_sweep(sweep, base_layers, str(resolve_path(stage.params["sweep"])), sweep_dir, base_cfg, plans)
    # The sweep's own parent run becomes a child of this stage's run.
    runner.tracker.set_tags(out["parent_run_id"], {PARENT_TAG: stage_run, "pipeline_run_id": runner.run_id,
                                                 "pipeline": runner.spec.name})
    return StageResult(fp, {"results": str(sweep_dir / "results.json")})


def run_compare(runner: Any, stage: StageSpec, fp: str, stage_run: str) -> StageResult:
    """Tonight's metrics of the input stages against earlier nights and the paper."""
    from platform.pipeline.compare import compare_stages

    names = [ref.split(".")[0] for ref in refs(stage.inputs)]
    m = stage_metrics(runner, names)
    units = {name: stage_units(runner, name) for name in names
             if runner.spec.stage(name).kind in ("train", "evaluate")}
    result = compare_stages(runner.tracker, runner.spec.name, runner.run_id, names, runner.spec, stage.params,
                            {m.primary: m.mode}, units)
    path = runner.stage_dir(stage.name) / "compare.json"
    atomic_write_text(path, json.dumps(result, indent=1))
    runner.tracker.log_artifact(stage_run, path)
    flags = {f"regression/{r['stage']}/{r['metric']}": float(r["regression"]) for r in result["rows"]}
    runner.tracker.log_metrics(stage_run, flags)
    n = sum(r["regression"] for r in result["rows"])
    runner.tracker.set_tags(stage_run, {"regressions": str(n)})
    runner.tracker.set_tags(runner.run_id, {"regressions": str(n)})
    for row in result["rows"]:
        if row["regression"]:
            print(f"[pipeline] REGRESSION {row['stage']} {row['metric']}: {row['current_mean']:.3f} "
                  f"vs {row['reference']:.3f} (band {row['band']:.3f})", flush=True)
    return StageResult(fp, {"result": str(path)})


def stage_units(runner: Any, name: str) -> list[dict]:
    """The per-seed unit dicts (seed order) of a train or evaluate stage's evaluations."""
    by_seed = runner.input(f"{name}.units") or {}
    return [by_seed[k] for k in sorted(by_seed, key=lambda k: int(k.removeprefix("seed")))]


def run_scorecard(runner: Any, stage: StageSpec, fp: str, stage_run: str) -> StageResult:
    """Each listed claim of the paper tested on the input stages' chains."""
    from platform.pipeline.fingerprint import code_version
    from platform.pipeline.scorecard import card_markdown, claims_of, score

    entries = claims_of(stage.params)
    names = {e[arm] for e in entries for arm in ("treatment", "control")}
    card = score(entries, {name: stage_units(runner, name) for name in sorted(names)})
    out = runner.stage_dir(stage.name)
    title = stage.params.get("title") or f"Reproduction scorecard: {runner.spec.name}"
    json_path, md_path = out / "scorecard.json", out / "scorecard.md"
    atomic_write_text(json_path, json.dumps(card, indent=1))
    atomic_write_text(md_path, card_markdown(card, title, time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
                                             runner.code or code_version()))
    for path in (json_path, md_path):
        runner.tracker.log_artifact(stage_run, path)
    runner.tracker.set_tags(stage_run, {f"claim.{r['claim']}": r["verdict"] for r in card["rows"]})
    runner.tracker.log_metrics(stage_run, {f"claim/{r['claim']}/diff": r["comparison"]["diff"]
                                           for r in card["rows"]})
    for r in card["rows"]:
        print(f"[pipeline] claim {r['claim']}: {r['verdict']} (ours {r['comparison']['diff']:+.3f} "
              f"[{r['comparison']['lo']:+.3f}, {r['comparison']['hi']:+.3f}])", flush=True)
    return StageResult(fp, {"result": str(json_path), "markdown": str(md_path)})


def run_report(runner: Any, stage: StageSpec, fp: str, stage_run: str) -> StageResult:
    """The HTML and markdown report of the input stages (and the compare stage's verdicts)."""
    from platform.pipeline.report import write_report

    compare_ref, card_ref = stage.inputs.get("compare"), stage.inputs.get("scorecard")
    compare = json.loads(Path(runner.input(compare_ref)).read_text()) if compare_ref else None
    card = json.loads(Path(runner.input(card_ref)).read_text()) if card_ref else None
    runs = [r.split(".")[0] for r in refs({k: v for k, v in stage.inputs.items()
                                          if k not in ("compare", "scorecard")})]
    out = runner.stage_dir(stage.name)
    m = stage_metrics(runner, runs)
    units = {name: stage_units(runner, name) for name in runs
             if runner.spec.stage(name).kind in ("train", "evaluate")}
    html, md = write_report(runner.tracker, runner.spec, runner.run_id, runs, compare, out, stage.params,
                            list(m.table), units, m.counts, card)
    for path in sorted(out.iterdir()):
        if path.suffix in (".html", ".md", ".png"):
            runner.tracker.log_artifact(stage_run, path)
            runner.tracker.log_artifact(runner.run_id, path, "report")
    print(f"[pipeline] report: {html}", flush=True)
    return StageResult(fp, {"html": str(html), "markdown": str(md)})


def train_seed(cfg: ExperimentConfig, run_dir: Path, evaluate: bool, tracker, run_id: str) -> dict:
    """Train (resuming if interrupted) and evaluate one seed; reuse its result if finished."""
    from platform.dashboard import log_dataset_file, system_metrics
    from platform.tracking_buffer import RunTracking
    from platform.train import run_experiment

    done = run_dir / "result.json"
    # metrics through the journal and its writer: a server outage never stops the training
    tracking = RunTracking(tracker, run_id, run_dir, cfg.tracking.retry_s, cfg.tracking.flush_timeout_s)
    try:
        if done.is_file():
            print(f"[pipeline] {run_dir}: already finished, reusing its result", flush=True)
            result = json.loads(done.read_text())
        else:
            with system_metrics(tracker.uri, run_id):
                out = run_experiment(cfg, run_dir, resume=True, evaluate=evaluate,
                                     on_metrics=tracking.log_metrics)
            metrics = out.get("metrics", {})
            result = {"checkpoint": out["checkpoint"],
                      "metrics": {k: v for k, v in metrics.items() if k != "details"},
                      "units": benchmarks.units(cfg, metrics["details"]) if "details" in metrics else {}}
            atomic_write_text(done, json.dumps(result, indent=1))
        tracking.log_metrics(result["metrics"], cfg.train.max_steps)
        tracking.log_checkpoint(result["checkpoint"])
        log_dataset_file(tracker, run_id, run_dir)
    finally:
        tracking.finish(status=None)  # the stage ends the run
    return result


def train_seed_task(config_yaml: str, run_dir: str, evaluate: bool, uri: str, experiment: str,
                    run_id: str) -> dict:
    """`train_seed` as a Ray task: rebuilds the config and the tracker on the worker."""
    from platform.tracking import Tracker

    cfg = from_yaml(config_yaml, source=f"{run_dir}/config.yaml")
    return train_seed(cfg, Path(run_dir), evaluate, Tracker(uri, experiment), run_id)


def outputs_exist(outputs: dict[str, Any]) -> bool:
    """Whether every file a stage's outputs name still exists."""
    for value in outputs.values():
        values = value.values() if isinstance(value, dict) else [value]
        for v in values:
            if isinstance(v, str) and (v.startswith("/") or v.startswith(".")) and not Path(v).exists():
                return False
    return True


EXECUTORS = {"train": run_train, "evaluate": run_evaluate, "sweep": run_sweep_stage,
             "compare": run_compare, "scorecard": run_scorecard, "report": run_report}
