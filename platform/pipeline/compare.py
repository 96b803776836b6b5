"""Nightly comparison: this night's metrics against earlier nights (MLflow) and the paper.

A metric regresses when this night's seed mean falls below the reference (the mean of the
last `history` nights' seed means) by more than its noise band, `max(k * sigma, min_band)`,
where sigma is the std across seeds pooled over those nights and this one. Earlier nights are
the MLflow runs of the same pipeline and stage whose config digest matches (a changed config
starts a new series; a changed commit does not, since catching those is the point). Runs that
merely reuse an earlier result (`reused=true`) are not counted as history.

The paper's tables come from `platform/paper_results.yaml` (keyed by the .tex table label).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from platform import stats
from platform.config import ConfigError, read_yaml, suggest
from platform.stats import estimate, mean_std

PAPER_FILE = Path(__file__).resolve().parent.parent / "paper_results.yaml"


def read_entries(path: Path, section: str, what: str, required: tuple[str, ...]) -> dict[str, dict]:
    """The non-empty mapping `section` of a YAML data file, each entry holding `required`."""
    entries = read_yaml(path).get(section)
    if not isinstance(entries, dict) or not entries:
        raise ConfigError(f"{path}: expected a non-empty mapping '{section}'")
    for name, entry in entries.items():
        lacking = [k for k in required if not isinstance(entry, dict) or k not in entry]
        if lacking:
            raise ConfigError(f"{path}: {what} {name!r} lacks '{lacking[0]}'")
    return entries


def load_paper_tables(path: Path = PAPER_FILE) -> dict[str, dict]:
    """The paper's tables: label -> {caption, keys, columns, rows}."""
    tables = read_entries(path, "tables", "table", ("keys", "columns", "rows"))
    for label, table in tables.items():
        for row in table["rows"]:
            missing = [k for k in table["keys"] if k not in row]
            unknown = [k for k in row if k not in table["keys"] and k not in table["columns"]]
            if missing or unknown:
                raise ConfigError(f"{path}: table {label!r} row {row!r}: missing keys {missing}, "
                                  f"unknown columns {unknown}")
    return tables


def paper_row(ref: dict, tables: dict[str, dict] | None = None) -> dict:
    """The one row of `ref = {table: <label>, where: {key: value}}`; ConfigError otherwise."""
    tables = tables if tables is not None else load_paper_tables()
    label = ref.get("table")
    if label not in tables:
        raise ConfigError(f"paper reference {ref!r}: unknown table{suggest(str(label), tables)}")
    where = ref.get("where") or {}
    rows = [r for r in tables[label]["rows"] if all(r.get(k) == v for k, v in where.items())]
    if len(rows) != 1:
        raise ConfigError(f"paper reference {ref!r}: matches {len(rows)} rows of {label!r}, "
                          f"need exactly 1 (keys: {tables[label]['keys']})")
    return {"table": label, **rows[0]}


def paper_column(metric: str) -> str:
    """The paper column of one of our metrics: `eval/avg_len` -> `avg_len`."""
    return metric.split("/")[-1]


# ---------------------------------------------------------------------------------------------
# Noise bands


def _std(values: list[float]) -> float:
    """Sample std, 0 for a single value (one seed shows no spread to compare with)."""
    std = mean_std(values)[1]
    return 0.0 if math.isnan(std) else std


def judge(current: list[float], nights: list[list[float]], mode: str = "max", k: float = 2.0,
          min_band: float = 0.0, units: list[list[float]] | None = None) -> dict[str, Any]:
    """Whether `current` (one value per seed) regressed against earlier `nights`; `units` (per
    seed, the per-chain values) gives tonight's mean its 95 % interval (platform/stats.py)."""
    if not current:
        raise ValueError("judge: no current values")
    cur_mean, cur_std = mean_std(current)[0], _std(current)
    est = estimate(units, rate=False) if units and any(len(u) for u in units) else \
        estimate([[v] for v in current], rate=False)
    out: dict[str, Any] = {"current_mean": cur_mean, "current_std": cur_std, "n": len(current),
                           "current_lo": est.lo, "current_hi": est.hi, "current_method": est.method,
                           "nights": len(nights), "reference": None, "band": None,
                           "sigma": None, "regression": False, "status": "no history"}
    nights = [n for n in nights if n]
    if not nights:
        return out
    means = [mean_std(n)[0] for n in nights]
    reference = sum(means) / len(means)
    groups = [g for g in nights + [current] if len(g) > 1]
    variances = [_std(g) ** 2 for g in groups]
    sigma = math.sqrt(sum(variances) / len(variances)) if variances else 0.0
    band = max(k * sigma, min_band)
    drop = reference - cur_mean if mode == "max" else cur_mean - reference
    regression = drop > band
    out.update(reference=reference, band=band, sigma=sigma, drop=drop, regression=regression,
               status="REGRESSION" if regression else "ok", night_means=means)
    return out


# ---------------------------------------------------------------------------------------------
# MLflow


def seed_runs(tracker, pipeline: str, stage: str, extra: str = "") -> list:
    """Finished per-seed runs of one pipeline stage, oldest first."""
    query = (f"tags.pipeline = '{pipeline}' and tags.stage = '{stage}' and "
             f"tags.kind = 'pipeline_seed' and attributes.status = 'FINISHED'{extra}")
    runs = tracker.client.search_runs([tracker.experiment_id], query, max_results=5000,
                                      order_by=["attributes.start_time ASC"])
    return list(runs)


def nights_of(runs: list, metric: str) -> dict[str, dict]:
    """Group seed runs by pipeline run: id -> {start, values, reused}, in start order."""
    nights: dict[str, dict] = {}
    for run in runs:
        if metric not in run.data.metrics:
            continue
        key = run.data.tags.get("pipeline_run_id", "")
        night = nights.setdefault(key, {"start": run.info.start_time, "values": [], "reused": False})
        night["values"].append(run.data.metrics[metric])
        night["reused"] = night["reused"] or run.data.tags.get("reused") == "true"
    return nights


def compare_stages(tracker, pipeline: str, run_id: str, stages: list[str], spec, params: dict,
                   default_metrics: dict[str, str], units: dict[str, list[dict]] | None = None) -> dict:
    """Compare this pipeline run's stages against earlier nights and the paper; the metrics are
    the stage's `metrics` ({name: max|min}), else `default_metrics` (the benchmark's primary).
    `units` (stage -> per-seed unit dicts) gives tonight's values their chain-level intervals."""
    units = units or {}
    metrics = params.get("metrics") or default_metrics
    history = int(params.get("history", 7))
    k, min_band = float(params.get("k", 2.0)), float(params.get("min_band", 0.0))
    tables = load_paper_tables()
    rows, series = [], {}
    for stage in stages:
        runs = seed_runs(tracker, pipeline, stage)
        mine = [r for r in runs if r.data.tags.get("pipeline_run_id") == run_id]
        if not mine:
            raise ConfigError(f"compare: stage '{stage}' has no finished seed runs in pipeline run {run_id}")
        digest = mine[0].data.tags.get("config_digest")
        same = [r for r in runs if r.data.tags.get("config_digest") == digest]
        ref = _paper_ref(spec, stage)
        paper = paper_row(ref, tables) if ref else None
        for metric, mode in metrics.items():
            nights = nights_of(same, metric)
            current = nights.pop(run_id, {"values": []})["values"]
            if not current:
                continue
            earlier = [n for n in nights.values() if not n["reused"]][-history:]
            per_seed = [u.get(metric, []) for u in units.get(stage, [])]
            verdict = judge(current, [n["values"] for n in earlier], mode, k, min_band, per_seed or None)
            row = {"stage": stage, "metric": metric, "mode": mode, **verdict,
                   "config_digest": digest, "values": list(current)}
            if paper is not None and paper_column(metric) in paper:
                row["paper"] = paper[paper_column(metric)]
                row["paper_std"] = paper.get(paper_column(metric) + "_std")
                row["paper_ref"] = f"{paper['table']}: " + ", ".join(
                    f"{key}={paper[key]}" for key in tables[paper["table"]]["keys"])
            rows.append(row)
            series[f"{stage}|{metric}"] = [
                {"start": n["start"], "mean": mean_std(n["values"])[0], "n": len(n["values"])}
                for n in earlier] + [{"start": None, "mean": verdict["current_mean"], "n": len(current)}]
    effects = _effects(params.get("effects") or [], rows, spec, tables, units)
    return {"pipeline": pipeline, "run_id": run_id, "k": k, "min_band": min_band,
            "history": history, "rows": rows, "series": series, "effects": effects}


def _paper_ref(spec, stage_name: str) -> dict | None:
    if spec is None:
        return None
    try:
        return spec.stage(stage_name).params.get("paper")
    except ConfigError:
        return None


def _effects(effects: list[dict], rows: list[dict], spec, tables: dict,
             units: dict[str, list[dict]]) -> list[dict]:
    """Does `better` beat `worse` here as it does in the paper? Each effect's difference is
    Welch's t on the two stages' seed means (per-chain outcomes when there are units, else the
    seeds' values), judged by the one verdict rule (platform.stats.verdicts, Holm over the
    effects) in the paper's direction: agrees, disagrees, or within noise."""
    out, raw, modes = [], {}, {}
    for i, effect in enumerate(effects):
        metric = effect.get("metric", "eval/avg_len")
        by = {(r["stage"], r["metric"]): r for r in rows}
        a, b = by.get((effect["better"], metric)), by.get((effect["worse"], metric))
        entry = {"better": effect["better"], "worse": effect["worse"], "metric": metric}
        out.append(entry)
        if a is None or b is None:
            entry["status"] = "missing"
            continue
        entry["ours"] = a["current_mean"] - b["current_mean"]
        ra, rb = _paper_ref(spec, effect["better"]), _paper_ref(spec, effect["worse"])
        col = paper_column(metric)
        if ra and rb:
            pa, pb = paper_row(ra, tables), paper_row(rb, tables)
            if col in pa and col in pb:
                entry["paper"] = pa[col] - pb[col]
        arms = []
        for stage, row in ((effect["better"], a), (effect["worse"], b)):
            per_seed = [u.get(metric, []) for u in units.get(stage, [])]
            arms.append(per_seed if any(len(x) for x in per_seed) else [[v] for v in row["values"]])
        raw[i] = stats.compare(*arms)
        modes[i] = "min" if entry.get("paper", 1.0) < 0 else "max"  # "better" = the paper's side
    judged = stats.verdicts(raw, modes) if raw else {}
    words = {"better": "agrees", "worse": "disagrees", stats.NO_DIFFERENCE: "within noise"}
    for i, c in judged.items():
        entry = out[i]
        entry.update(lo=c.lo, hi=c.hi, p_holm=c.p_holm, verdict=c.verdict)
        entry["status"] = "no paper value" if "paper" not in entry else words.get(c.verdict, c.verdict)
    return out
