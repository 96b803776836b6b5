"""The sweep driver: one MLflow parent run, the trials on Ray Tune, the results table and plot.

Re-running the same command resumes: finished trials are read back from their `result.json`,
an interrupted trial continues from its last checkpoint, and the same MLflow parent run is
reused. A trial that crashes is retried (`max_failures`).

With sequential evaluation (the sweep file's `sequential`), each trial evaluates the first
round of chains; after Tune's phase the driver evaluates the next rounds of the settings that
`platform.eval.sequential.plan` keeps open, from each trial's checkpoint, storing every round as
`trials/<key>/rounds/<first>-<last>.json` (a rerun reuses them).
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import time
from collections.abc import Callable
from pathlib import Path

from platform import benchmarks
from platform.config import ExperimentConfig, Layer, dump_yaml, flatten, from_yaml, to_dict
from platform.eval import sequential as seq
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
from platform.sweep.spec import SequentialSpec, SweepSpec, setting_label
from platform.sweep.trials import (
    RUN_ID_FILE,
    ResultError,
    SweepContext,
    TrialPlan,
    load_result_file,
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
        sequential = None
        if spec.sequential.enabled and rows:
            sequential = {"round_chains": spec.sequential.round_chains,
                          "max_chains": spec.sequential.max_chains}
            seq_plan = run_rounds(rows, list(spec.params), spec.metric.name, spec.metric.mode,
                                  reference_setting(spec, base_cfg), spec.sequential, sweep_dir,
                                  functools.partial(evaluate_round, sweep_dir))
            chains_run, saving = log_sequential(tracker, parent_id, sweep_dir, rows, list(spec.params),
                                                spec.metric.name, seq_plan, spec.sequential.max_chains)
            print(f"[sweep] sequential: {chains_run} of {len(rows) * spec.sequential.max_chains} chains "
                  f"run (saving {100 * saving:.0f} % against every seed to max_chains)", flush=True)
        shown = list(dict.fromkeys([spec.metric.name, *names.table]))
        tasks = sorted({m for r in rows for m in r["units"] if names.per_task and m.startswith(names.per_task)})
        table = build_table(rows, list(spec.params), shown + tasks, spec.metric.name, spec.metric.mode,
                            reference_setting(spec, base_cfg), names.counts, sequential=sequential)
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
        n_expected = len(plans) if spec.search.algorithm == "grid" else spec.search.num_samples
        end_sweep_run(tracker, spec, sweep_dir, parent_id, table, rows, done, n_expected)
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


def round_path(sweep_dir: Path, key: str, first: int, end: int) -> Path:
    """Where a trial's round of chains [first, end) is stored: `rounds/<first>-<end - 1>.json`."""
    return Path(sweep_dir) / "trials" / key / "rounds" / f"{first}-{end - 1}.json"


def merge_units(units: dict[str, list[float]], later: dict[str, list[float]]) -> dict[str, list[float]]:
    """A trial's units followed by those of its next chains (per metric, in chain order)."""
    out = {m: list(v) for m, v in units.items()}
    for m, v in later.items():
        out.setdefault(m, []).extend(v)
    return out


def stored_rounds(sweep_dir: Path, key: str) -> dict[int, dict]:
    """The rounds stored for a trial by their first chain (a resumed sweep evaluates none of
    them again); one that cannot be read is left out, with a warning, and evaluated again."""
    folder = Path(sweep_dir) / "trials" / key / "rounds"
    stored = {}
    for path in sorted(folder.glob("*.json")) if folder.is_dir() else []:
        try:
            data = load_result_file(path)
            stored[int(data["first"])] = data
        except (ResultError, KeyError, TypeError, ValueError) as err:
            print(f"[sweep] warning: {path}: not a readable round ({err}); evaluating it again",
                  flush=True)
    return stored


def continue_units(units: dict[str, list[float]], stored: dict[int, dict], rounds: list[dict],
                   primary: str) -> dict[str, list[float]]:
    """`units` followed by the stored rounds that continue them, one after the other (each
    moved from `stored` to `rounds`); a round of another size stays where it is, unused."""
    while len(units.get(primary, [])) in stored:
        rounds.append(stored.pop(len(units.get(primary, []))))
        units = merge_units(units, rounds[-1]["units"])
    return units


def evaluate_round(sweep_dir: Path, key: str, first: int, end: int) -> dict:
    """Evaluate chains [first, end) of a finished trial's checkpoint with the trial's planned
    config; {"first", "end", "units", "metrics", "details"}."""
    import dataclasses

    from platform.evaluate import evaluate_checkpoint

    result = read_result(sweep_dir, key)
    ckpt = result.get("checkpoint") or result.get("shared_checkpoint")
    if not ckpt or not Path(ckpt).is_dir():
        raise ValueError(f"{Path(sweep_dir) / 'trials' / key / 'result.json'}: names no checkpoint "
                         f"directory ({ckpt!r}) to evaluate chains {first}-{end - 1} of")
    cfg = from_yaml(read_plan(sweep_dir, key).config_yaml, f"plans/{key}.yaml")
    cfg = dataclasses.replace(cfg, eval=dataclasses.replace(
        cfg.eval, first_chain=first, num_chains=end - first, record_chains=0))
    print(f"[sweep] {key}: evaluating chains {first}-{end - 1}", flush=True)
    metrics = evaluate_checkpoint(ckpt, cfg)
    details = metrics.pop("details")
    return {"first": first, "end": end, "units": benchmarks.units(cfg, details),
            "metrics": {k: v for k, v in metrics.items() if isinstance(v, int | float)}, "details": details}


def run_rounds(rows: list[dict], param_keys: list[str], primary: str, mode: str, reference: dict,
               sequential: SequentialSpec, sweep_dir: Path,
               evaluate: Callable[[str, int, int], dict]) -> seq.Plan:
    """Sequential evaluation after Tune's phase: merge each row's stored rounds into its units,
    then until `platform.eval.sequential.plan` stops every setting, evaluate the next chains of
    every seed of the settings that go on (`evaluate(key, first, end)`), storing each round
    atomically before using it. Updates `rows` in place; returns the final Plan."""
    by_label: dict[str, list[dict]] = {}
    first: dict[str, tuple[dict, list[dict]]] = {}  # key -> (the trial's own units, its rounds)
    stored: dict[str, dict[int, dict]] = {}
    for row in rows:
        label = setting_label({k: row["params"].get(k) for k in param_keys}, param_keys)
        by_label.setdefault(label, []).append(row)
        stored[row["key"]] = stored_rounds(sweep_dir, row["key"])
        first[row["key"]] = (row["units"], [])
        row["units"] = continue_units(row["units"], stored[row["key"]], first[row["key"]][1], primary)
    wanted = setting_label({k: reference.get(k) for k in param_keys}, param_keys) if reference else None
    ref_label = wanted if wanted in by_label else next(iter(by_label))
    while True:
        outcomes = {label: [r["units"].get(primary, []) for r in rs] for label, rs in by_label.items()}
        plan = seq.plan(outcomes, ref_label, mode, sequential.round_chains, sequential.max_chains)
        if plan.next_chains is None:
            break
        ran = 0
        for label in plan.go_on():
            for row in by_label[label]:
                n = len(row["units"].get(primary, []))
                if n >= plan.next_chains:
                    continue
                done = evaluate(row["key"], n, plan.next_chains)
                atomic_write_text(round_path(sweep_dir, row["key"], n, plan.next_chains),
                                  json.dumps(done, indent=1))
                first[row["key"]][1].append(done)
                row["units"] = continue_units(merge_units(row["units"], done["units"]),
                                              stored[row["key"]], first[row["key"]][1], primary)
                ran += 1
        if not ran:  # cannot happen with a consistent plan; never loop forever on one
            print(f"[sweep] sequential: nothing to evaluate for the look at {plan.next_chains} "
                  "chains; stopping here", flush=True)
            break
    # a seed with more chains stored than its setting's stopping point (rounds of an earlier
    # run with fewer seeds) counts up to that point only: the table is what the plan judged
    for label, rs in by_label.items():
        state = plan.settings[label]
        for row in rs if not state.go_on else []:
            units, rounds = first[row["key"]]
            for done in rounds:
                if int(done["end"]) <= state.chains:
                    units = merge_units(units, done["units"])
            row["units"] = units
    return plan


def merged_metrics(units: dict[str, list[float]], primary: str) -> dict[str, float]:
    """A trial's metrics recomputed from its merged units: each metric is the mean over its
    units (avg_len over chains, sr_i over chains, a task's rate over its attempts)."""
    out: dict[str, float] = {m: sum(v) / len(v) for m, v in units.items() if v}
    for m, v in units.items():
        if m.startswith("eval/task/"):
            out[m.replace("eval/task/", "eval/task_n/")] = len(v)
    out["eval/num_chains"] = len(units.get(primary, []))
    return out


def log_sequential(tracker: Tracker, parent_id: str, sweep_dir: Path, rows: list[dict],
                   param_keys: list[str], primary: str, plan: seq.Plan, max_chains: int) -> tuple[int, float]:
    """After the rounds: each row's metrics from its merged units, logged again on its child
    run with tag `sweep.stopped`; `sweep/chains_run` and `sweep/chain_saving` (against every
    seed to max_chains) on the parent. Returns (chains run, saving)."""
    for row in rows:
        label = setting_label({k: row["params"].get(k) for k in param_keys}, param_keys)
        metrics = merged_metrics(row["units"], primary)
        row["metrics"] = {**row["metrics"], **metrics}
        id_file = Path(sweep_dir) / "trials" / row["key"] / RUN_ID_FILE
        if id_file.is_file():
            run_id = id_file.read_text().strip()
            step = from_yaml(read_plan(sweep_dir, row["key"]).config_yaml).train.max_steps
            tracker.log_metrics(run_id, metrics, step=step)
            tracker.set_tags(run_id, {"sweep.stopped": plan.settings[label].reason})
    chains_run = sum(len(r["units"].get(primary, [])) for r in rows)
    saving = 1.0 - chains_run / (len(rows) * max_chains) if rows else 0.0
    tracker.log_metrics(parent_id, {"sweep/chains_run": chains_run, "sweep/chain_saving": saving})
    return chains_run, saving


def end_sweep_run(tracker: Tracker, spec: SweepSpec, sweep_dir: Path, parent_id: str, table: dict,
                  rows: list[dict], done: int, expected: int) -> str:
    """End the parent run FINISHED when every expected trial finished (and only then register
    the champion: a partial table must not move `@champion`), else FAILED; returns the status."""
    if done == expected:
        register_sweep_champion(tracker, spec, sweep_dir, parent_id, table, rows)
        status = "FINISHED"
    else:
        print(f"[sweep] {done} of {expected} trials finished: no champion registered "
              f"(model sweep-{spec.name} keeps its @champion); rerun the same command to resume",
              flush=True)
        status = "FAILED"
    tracker.end_run(parent_id, status)
    return status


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
