"""The sweep driver: one MLflow parent run, the trials on Ray Tune, the results table and plot.

Re-running the same command resumes: finished trials are read back from their `result.json`,
an interrupted trial continues from its last checkpoint, and the same MLflow parent run is
reused. A trial that crashes is retried (`max_failures`).
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import time
from pathlib import Path

from platform import benchmarks
from platform.config import ExperimentConfig, Layer, dump_yaml, flatten, from_yaml, to_dict
from platform.files import atomic_write_text
from platform.paths import resolve_path
from platform.sweep.callback import trial_tracker
from platform.sweep.results import (
    best_entry,
    build_table,
    format_html,
    format_table,
    plot_table,
    summary_metrics,
    summary_tags,
    table_columns,
)
from platform.sweep.search import grid_space, optuna_searcher, optuna_space, plain
from platform.sweep.spec import SweepSpec
from platform.sweep.trials import (
    RUN_ID_FILE,
    SweepContext,
    TrialPlan,
    max_concurrent,
    read_plan,
    read_result,
    run_trial,
    trial_demand,
    trial_resources,
    write_plan,
)
from platform.tracking import Tracker


def default_sweep_dir(spec: SweepSpec, base_cfg: ExperimentConfig) -> Path:
    """`runs/sweeps/<sweep>/<base name>_<hash>`: trials of another base config never mix in."""
    digest = hashlib.sha1(dump_yaml(base_cfg).encode()).hexdigest()[:8]
    return resolve_path(base_cfg.output_dir) / "sweeps" / spec.name / f"{base_cfg.name}_{digest}"


def reference_setting(spec: SweepSpec, base_cfg: ExperimentConfig) -> dict:
    """The sweep file's `reference`, else the base config's own values of the swept keys (the
    preset's, i.e. the paper's choice), else {} (the first setting)."""
    if spec.reference:
        return dict(spec.reference)
    base = flatten(to_dict(base_cfg))
    return {k: base[k] for k in spec.params if k in base}


def run_sweep(spec: SweepSpec, base_layers: list[Layer], source: str, sweep_dir: Path,
              base_cfg: ExperimentConfig, plans: list[TrialPlan]) -> dict:
    """Run (or resume) the sweep's trials on Ray Tune and build the results table.

    `plans` are the grid trials the driver resolved (platform.sweep.trials.plan_trials); an
    optuna search resolves its trials as Optuna suggests them. One driver per sweep dir: a
    second one stops at once, naming the first's PID (platform/locks.py).
    """
    from platform.locks import exclusive_dir

    with exclusive_dir(sweep_dir, "sweep", resume=True):  # re-running a sweep always resumes
        return _run_sweep(spec, base_layers, source, sweep_dir, base_cfg, plans)


def _run_sweep(spec: SweepSpec, base_layers: list[Layer], source: str, sweep_dir: Path,
               base_cfg: ExperimentConfig, plans: list[TrialPlan]) -> dict:
    import ray
    from ray import tune

    from platform.cluster import init_ray
    from platform.dashboard import log_table, share_study_view
    from platform.tracking import log_run_record, resume_or_start_run, tracker_for

    os.environ.setdefault("TUNE_DISABLE_STRICT_METRIC_CHECKING", "1")
    sweep_dir.mkdir(parents=True, exist_ok=True)
    tracker = tracker_for(base_cfg)
    parent_id, new = resume_or_start_run(tracker, sweep_dir / "mlflow_parent_run_id", f"sweep-{spec.name}",
                                         tags={"kind": "sweep"})
    if new:
        log_run_record(tracker, parent_id, dump_yaml(base_cfg))
        tracker.log_text(parent_id, Path(source).read_text(), "sweep.yaml")
    print(f"[sweep] MLflow parent run {parent_id} ({tracker.uri})", flush=True)
    t0 = time.time()
    try:
        init_ray()
        benchmarks.prepare(base_cfg)  # once, here: parallel trials would race to collect it
        for plan in plans:
            write_plan(sweep_dir, plan)
        cfgs = [from_yaml(p.config_yaml, f"plans/{p.key}.yaml") for p in plans] or [base_cfg]
        max_conc = spec.search.max_concurrent or max_concurrent(
            ray.cluster_resources(), [trial_demand(c, spec.cpu_per_trial) for c in cfgs])
        if spec.search.algorithm == "optuna":
            search_alg, num_samples = optuna_searcher(spec, base_layers, source, sweep_dir), spec.search.num_samples
            space = optuna_space(spec)
        else:
            search_alg, num_samples, space = None, 1, grid_space(plans)
        tuner = tune.Tuner(
            tune.with_resources(tune.with_parameters(run_trial, ctx=SweepContext(str(sweep_dir))),
                                functools.partial(trial_resources, sweep_dir=str(sweep_dir),
                                                  cpu_per_trial=spec.cpu_per_trial)),
            param_space=space,
            tune_config=tune.TuneConfig(
                metric=spec.metric.name, mode=spec.metric.mode, search_alg=search_alg,
                num_samples=num_samples, max_concurrent_trials=max_conc,
                trial_dirname_creator=lambda t: f"trial_{t.trial_id}",
            ),
            run_config=tune.RunConfig(
                name="tune", storage_path=str(sweep_dir),
                failure_config=tune.FailureConfig(max_failures=spec.max_failures),
                callbacks=[trial_tracker(tracker, parent_id, sweep_dir)],
                verbose=1,
            ),
        )
        grid = tuner.fit()
        rows, done = [], 0
        for res in grid:
            if res.error is not None or not (res.metrics or {}).get("done"):
                print(f"[sweep] a trial failed after retries: {res.error}", flush=True)
                continue
            done += 1
            trial = res.config["trial"]
            for key in trial["runs"]:
                result = read_result(sweep_dir, key)
                rows.append({"key": key, "params": {k: plain(v) for k, v in trial["params"].items()},
                             "seed": read_plan(sweep_dir, key).seed,
                             "metrics": {k: v for k, v in result.items()
                                         if k.startswith("eval/") and isinstance(v, int | float)},
                             "units": result.get("units", {})})
        names = benchmarks.metrics(base_cfg)
        shown = list(dict.fromkeys([spec.metric.name, *names.table]))
        tasks = sorted({m for r in rows for m in r["units"] if names.per_task and m.startswith(names.per_task)})
        table = build_table(rows, list(spec.params), shown + tasks, spec.metric.name, spec.metric.mode,
                            reference_setting(spec, base_cfg), names.counts)
        text = format_table(table, shown)
        task_text = format_table(table, tasks, comparisons=False) if tasks else ""
        out = sweep_dir / "results.md"
        atomic_write_text(out, f"# {spec.name}\n\n{text}\n\nPer-task success:\n\n{task_text}\n")
        atomic_write_text(sweep_dir / "results.json", json.dumps({"rows": rows, "table": table}, indent=1))
        plot = sweep_dir / f"{spec.name}_{spec.metric.name.replace('/', '_')}.png"
        plot_table(table, spec.metric.name, plot)
        html = sweep_dir / "results.html"
        atomic_write_text(html, format_html(spec.name, table, shown, plot, tasks))
        for path in (out, html, sweep_dir / "results.json", plot):
            tracker.log_artifact(parent_id, path)
        log_table(tracker, parent_id, table_columns(table, shown), "results_table.json")
        # a few numbers and tags on the parent; every setting's numbers are in the table
        tracker.log_metrics(parent_id, summary_metrics(table))
        tracker.log_metrics(parent_id, {"sweep/wall_s": time.time() - t0, "sweep/trials_ok": done})
        view = share_study_view(tracker, f"sweep-{spec.name}", parent_id, "sweep.setting")
        tracker.set_tags(parent_id, {**summary_tags(table), **({"sweep.view": view} if view else {})})
        register_sweep_champion(tracker, spec, sweep_dir, parent_id, table, rows)
        n_expected = len(plans) if spec.search.algorithm == "grid" else spec.search.num_samples
        status = "FINISHED" if done == n_expected else "FAILED"
        tracker.end_run(parent_id, status)
    except BaseException:
        tracker.end_run(parent_id, "KILLED")
        raise
    print(f"\n[sweep] {spec.name}: {done} trials in {time.time() - t0:.0f}s\n\n{text}\n")
    if task_text:
        print(f"Per-task success:\n\n{task_text}\n")
    print(f"[sweep] table: {out}\n[sweep] plot: {plot}\n[sweep] MLflow: mlflow ui --backend-store-uri "
          f"{tracker.uri}  (parent run {parent_id}; the trials grouped by setting: <ui>/{view or ''})")
    return {"rows": rows, "table": table, "text": text, "parent_run_id": parent_id,
            "wall_s": time.time() - t0, "trials_ok": done, "trials_expected": n_expected}


def champion_row(table: dict, rows: list[dict]) -> dict | None:
    """The run (setting and seed) to register: the best setting by the primary metric's mean
    and mode, and of its seeds the one with the best primary metric."""
    best = best_entry(table)
    if best is None:
        return None
    primary, sign = table["primary"], (1.0 if table["mode"] == "max" else -1.0)
    mine = [r for r in rows if {k: r["params"].get(k) for k in best["setting"]} == best["setting"]
            and primary in r["metrics"]]
    return max(mine, key=lambda r: sign * r["metrics"][primary]) if mine else None


def register_sweep_champion(tracker: Tracker, spec: SweepSpec, sweep_dir: Path, parent_id: str, table: dict,
                            rows: list[dict]) -> int | None:
    """The champion's checkpoint as the parent's `champion/` artifacts, registered as model
    `sweep-<name>` with alias `champion` (best effort: printed and skipped when it cannot be)."""
    from platform.dashboard import register_champion

    row = champion_row(table, rows)
    if row is None:
        print("[sweep] no trial has the primary metric: no champion registered", flush=True)
        return None
    result = read_result(sweep_dir, row["key"])
    ckpt = result.get("checkpoint") or result.get("shared_checkpoint")
    if not ckpt or not Path(ckpt).is_dir():
        print(f"[sweep] {row['key']}: result.json names no checkpoint directory ({ckpt!r}): "
              "no champion registered", flush=True)
        return None
    id_file = sweep_dir / "trials" / row["key"] / RUN_ID_FILE
    best = best_entry(table)
    tags = {"source_run_id": id_file.read_text().strip() if id_file.is_file() else "",
            "setting": best["label"], "seed": str(row["seed"]), "trial": row["key"],
            table["primary"]: f"{row['metrics'][table['primary']]:.4g}"}
    return register_champion(tracker, f"sweep-{spec.name}", parent_id, ckpt, tags,
                             f"best checkpoint of sweep {spec.name} by {table['primary']} ({table['mode']})")
