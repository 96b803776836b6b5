"""The results of a sweep: one row per setting, each metric's mean with its 95 % interval (a
t interval on the seed means), the primary metric's difference to the reference setting
(Welch's t on the seed means) with a Holm-corrected p-value and the verdict of the one rule,
`platform.stats.verdicts` (docs/statistics.md); with sequential evaluation, also how many
chains each setting ran and why it stopped (platform/eval/sequential.py)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from platform import stats
from platform.eval import sequential as seq
from platform.sweep.spec import setting_label


def build_table(rows: list[dict], param_keys: list[str], metrics: list[str], primary: str,
                mode: str, reference: dict[str, Any] | None, counts: tuple[str, ...] = (),
                sequential: Mapping[str, int] | None = None) -> dict:
    """Group the runs (one per setting and seed, with per-unit values) by setting and compute
    every setting's estimates and the comparisons against the reference setting.

    `reference` names the reference setting's params (None: the first setting); `counts` are
    the metrics whose units are counts rather than successes (no Wilson interval);
    `sequential` ({round_chains, max_chains}) replays the sequential looks on the chains, so
    each comparison is judged at the look that decided it and each row says why it stopped."""
    groups: dict[str, dict] = {}
    for row in rows:
        setting = {k: row["params"].get(k) for k in param_keys}
        entry = groups.setdefault(setting_label(setting, param_keys), {"setting": setting, "seeds": [], "units": []})
        entry["seeds"].append(row["seed"])
        entry["units"].append(row["units"])
    if not groups:
        return {"settings": [], "reference": None, "primary": primary, "mode": mode, "detectable": None}
    ref_label = next(iter(groups))
    if reference:
        wanted = setting_label({k: reference.get(k) for k in param_keys}, param_keys)
        if wanted in groups:
            ref_label = wanted
    table = []
    per_metric = {m: {label: [u.get(m, []) for u in e["units"]] for label, e in groups.items()} for m in metrics}
    outcomes = {label: g for label, g in per_metric.get(primary, {}).items() if any(len(x) for x in g)}
    plan = None
    if primary in per_metric and ref_label in outcomes and sequential:
        plan = seq.plan(outcomes, ref_label, mode, int(sequential["round_chains"]), int(sequential["max_chains"]))
        comparisons = plan.comparisons
    elif ref_label in outcomes:
        comparisons = stats.compare_all(outcomes, ref_label, mode)
    else:
        comparisons = {}
    for label, e in groups.items():
        estimates = {m: stats.estimate(g[label], rate=m not in counts).as_dict() for m, g in per_metric.items()
                     if any(len(x) for x in g[label])}
        lengths = [len(u.get(primary, [])) for u in e["units"]]
        entry = {"label": label, "setting": e["setting"], "seeds": e["seeds"], "units": sum(lengths),
                 "chains": min(lengths) if lengths else 0, "estimates": estimates,
                 "reference": label == ref_label,
                 "comparison": comparisons[label].as_dict() if label in comparisons else None}
        if plan is not None and label in plan.settings:
            entry["stopped"] = plan.settings[label].reason
        table.append(entry)
    seed_level = [c for c in comparisons.values() if c.seed_level and math.isfinite(c.se) and c.se > 0]
    detectable = None
    if seed_level:
        mid = sorted(seed_level, key=lambda c: c.se)[len(seed_level) // 2]
        detectable = stats.detectable_difference(mid.se, len(comparisons), df=mid.df)
    out = {"settings": table, "reference": ref_label, "primary": primary, "mode": mode,
           "comparisons": len(comparisons), "detectable": detectable,
           "needs": _seeds_needed(outcomes, comparisons, primary)}
    if plan is not None:
        out["sequential"] = {"round_chains": int(sequential["round_chains"]), "max_chains": plan.looks[-1],
                             "saving": plan.saving()}
    return out


def _seeds_needed(outcomes: dict[str, stats.Groups], comparisons: dict[str, stats.Comparison],
                  primary: str) -> dict | None:
    """How many seeds per setting a verdict needs, on the table's largest difference and on the
    metric's reference effects (Spread.effects), from the spreads measured in the table (two
    seeds or more) or else the ones on record (platform.stats.SPREADS)."""
    diffs = [abs(c.diff) for c in comparisons.values() if math.isfinite(c.diff)]
    if not diffs:
        return None
    record = stats.SPREADS.get(primary)
    measured = stats.spread_of(outcomes)
    if measured is not None:
        (tau, sigma), source = measured, "measured in this table"
    elif record is not None:
        tau, sigma, source = record.tau, record.sigma, f"on record: {record.source}"
    else:
        return {"delta": max(diffs), "seeds": None, "tau": None, "sigma": None, "source": None}
    chains = max(1, min(len(g) for groups in outcomes.values() for g in groups if len(g)))
    m = max(1, len(comparisons))
    # a difference within rounding of 0 (an A/A table) asks for no count of its own
    delta = max(diffs) if max(diffs) >= 0.01 else None
    effects = record.effects if record is not None else ()
    return {"delta": delta, "tau": tau, "sigma": sigma, "source": source, "chains": chains,
            "seeds": stats.seeds_needed(delta, tau, sigma, chains, m) if delta else None,
            "effects": {e: stats.seeds_needed(e, tau, sigma, chains, m) for e in effects}}


def _count(k: int | None) -> str:
    return str(k) if k else "more than 200"


def table_cells(table: dict, metrics: list[str], comparisons: bool = True) -> tuple[list[str], list[list[str]]]:
    """The header and the rows of the results table as text cells (markdown and HTML share them)."""
    short = table["primary"].replace("eval/", "")
    sequential = comparisons and "sequential" in table
    head = ["setting", "n (seeds x units)"] + (["stopped"] if sequential else [])
    head += [m.replace("eval/", "") for m in metrics]
    head += [f"Δ {short} vs reference", "p (Holm)", "verdict"] if comparisons else []
    rows = []
    for entry in table["settings"]:
        k = len(entry["seeds"])
        cells = [entry["label"], f"{entry['units']} ({k} x {entry.get('chains', entry['units'] // max(1, k))})"]
        if sequential:
            reason = entry.get("stopped", "-")
            cells.append(reason if reason in ("open", "-") else f"{reason} at {entry['chains']}")
        for m in metrics:
            e = entry["estimates"].get(m)
            cells.append(stats.fmt_estimate(stats.Estimate(**e)) if e else "-")
        c = entry["comparison"]
        if not comparisons:
            pass
        elif entry["reference"]:
            cells += ["reference", "-", "-"]
        elif c:
            comp = stats.Comparison(**c)
            cells += [stats.fmt_diff(comp), stats.fmt_p(comp.p_holm), comp.verdict]
        else:
            cells += ["-", "-", "-"]
        rows.append(cells)
    return head, rows


def format_table(table: dict, metrics: list[str], comparisons: bool = True) -> str:
    """The markdown table (with the comparison columns and reading notes, or without)."""
    head, rows = table_cells(table, metrics, comparisons)
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(cells) + " |" for cells in rows]
    return "\n".join(lines) + ("\n\n" + notes(table) if comparisons else "")


def table_columns(table: dict, metrics: list[str]) -> dict[str, list]:
    """The results table as columns of plain values (MLflow's table artifact): per metric its
    mean and interval, then the primary metric's comparison with the reference."""
    cols: dict[str, list] = {"setting": [], "seeds": [], "units": [], "chains per seed": [], "stopped": []}
    for m in metrics:
        cols.update({f"{m} mean": [], f"{m} lo": [], f"{m} hi": []})
    cols.update({"diff vs reference": [], "lo": [], "hi": [], "df": [], "p (Holm)": [], "verdict": []})
    for entry in table["settings"]:
        cols["setting"].append(entry["label"])
        cols["seeds"].append(len(entry["seeds"]))
        cols["units"].append(entry["units"])
        cols["chains per seed"].append(entry.get("chains"))
        cols["stopped"].append(entry.get("stopped"))
        for m in metrics:
            e = entry["estimates"].get(m) or {}
            for part in ("mean", "lo", "hi"):
                cols[f"{m} {part}"].append(e.get(part))
        c = {} if entry["reference"] else (entry["comparison"] or {})
        for col, key in (("diff vs reference", "diff"), ("lo", "lo"), ("hi", "hi"), ("df", "df"),
                         ("p (Holm)", "p_holm")):
            value = c.get(key)
            cols[col].append(value if isinstance(value, float) and math.isfinite(value) else None)
        cols["verdict"].append("reference" if entry["reference"] else c.get("verdict", "-"))
    return cols


def format_html(title: str, table: dict, metrics: list[str], plot: Path | None = None,
                tasks: list[str] | None = None) -> str:
    """A standalone HTML page: the results table, its reading notes, the comparison plot
    (embedded as a base64 PNG, so the MLflow artifact viewer shows it without other files)
    and the per-task table."""
    import base64
    import html

    def render(head: list[str], rows: list[list[str]]) -> str:
        th = "".join(f"<th>{html.escape(h)}</th>" for h in head)
        trs = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in rows)
        return f"<table><thead><tr>{th}</tr></thead><tbody>{trs}</tbody></table>"

    parts = [f"<h1>{html.escape(title)}</h1>", render(*table_cells(table, metrics)),
             f"<p>{html.escape(notes(table))}</p>"]
    if plot is not None and plot.is_file():
        data = base64.b64encode(plot.read_bytes()).decode()
        parts.append(f'<img alt="{html.escape(plot.name)}" src="data:image/png;base64,{data}">')
    if tasks:
        parts += ["<h2>Per-task success</h2>", render(*table_cells(table, tasks, comparisons=False))]
    style = ("body{font-family:sans-serif;margin:1.5em} table{border-collapse:collapse;margin:1em 0}"
             "td,th{border:1px solid #bbb;padding:4px 8px;text-align:left} th{background:#eee}")
    return (f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
            f"<style>{style}</style></head><body>{''.join(parts)}</body></html>\n")


def notes(table: dict) -> str:
    """How to read the table: what n counts, the intervals, the test, the verdicts' reach and
    how many seeds a verdict would need (docs/statistics.md)."""
    short = table["primary"].replace("eval/", "")
    text = ("n = seeds x evaluation units per seed (chains or episodes); the training seed is the "
            "unit of replication. Brackets: 95 % intervals, a t interval on the seed means (k - 1 "
            "df for k seeds); with one seed, the chains' interval of that one trained policy "
            "(Wilson's for a rate); a rate's interval is at least Wilson's over all its units.")
    if not table.get("comparisons"):
        return text
    one_seed = any(e["comparison"] and e["comparison"]["seeds_a"] < 2 or
                   e["comparison"] and e["comparison"]["seeds_b"] < 2 for e in table["settings"])
    text += (f" Δ: each setting minus the reference ({table['reference']}); with two seeds or more "
             f"per setting, Welch's t on the seed means (its df in brackets), so both the "
             f"between-seed and the chain-level noise are in the interval and p; p Holm-corrected "
             f"over the table's seed-level comparisons; verdicts at alpha = {stats.ALPHA}.")
    seq_info = table.get("sequential")
    if seq_info:
        text += (f" Sequential: rounds of {seq_info['round_chains']} chains per seed up to "
                 f"{seq_info['max_chains']}; a look before the last rejects at p (Holm) < "
                 f"{stats.INTERIM_ALPHA}, the last at alpha less those; a comparison stops as "
                 f"futile when its conditional power is below {stats.FUTILITY:.0%}; stopped says "
                 f"why each row stopped; {seq_info['saving']:.0%} of the fixed design's chains "
                 f"were not run.")
    if table.get("detectable") is not None:
        text += (f" This design detects a difference in {short} of about "
                 f"{table['detectable']:.2f} with {stats.POWER:.0%} power; a smaller true "
                 f"effect can read \"{stats.NO_DIFFERENCE}\".")
    if one_seed:
        # with one seed there is no estimate of training's own noise: a row compares policies
        text += (" A row with one training seed compares these two trained policies on these "
                 "chains (the chain-level Δ, for information), not the settings: training noise "
                 "(another seed, or another CPU's float rounding) is not in it; add seeds "
                 "(`search.seeds`) for a verdict.")
    needs = table.get("needs")
    if needs and needs.get("tau") is not None:
        parts = [f"{_count(k)} for {'a true Δ of ' if i == 0 else ''}{e:.1f}"
                 for i, (e, k) in enumerate(needs.get("effects", {}).items())]
        if needs["delta"] is not None:
            parts.append(f"{_count(needs['seeds'])} for the largest difference here ({needs['delta']:.2f})")
        text += (f" Seeds per setting a verdict on {short} needs at {needs['chains']} chains each "
                 f"({stats.POWER:.0%} power, Holm's strictest threshold), from between-seed SD "
                 f"τ = {needs['tau']:.2f} and chain SD σ = {needs['sigma']:.2f} ({needs['source']}): "
                 + ", ".join(parts) + "; a smaller difference needs more.")
    elif needs:
        text += (f" How many seeds a verdict on {short} needs cannot be said yet: no between-seed "
                 f"spread is measured for it; run two seeds or more.")
    return text


def plot_table(table: dict, metric: str, path: Path) -> None:
    """A bar plot of `metric` per setting with its 95 % intervals as error bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    entries = [e for e in table["settings"] if metric in e["estimates"]]
    labels = [e["label"] for e in entries]
    means = [e["estimates"][metric]["mean"] for e in entries]
    err = [[m - e["estimates"][metric]["lo"] for m, e in zip(means, entries, strict=True)],
           [e["estimates"][metric]["hi"] - m for m, e in zip(means, entries, strict=True)]]
    fig, ax = plt.subplots(figsize=(max(4, 1.6 * len(labels)), 3.5))
    ax.bar(range(len(labels)), means, yerr=err, capsize=4, color="#4c72b0")
    ax.set_xticks(range(len(labels)), labels, rotation=20, ha="right")
    ax.set_ylabel(f"{metric} (95 % CI)")
    ax.set_title(path.stem)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def mlflow_key(text: str) -> str:
    """`text` with the characters MLflow metric names may not hold replaced."""
    return "".join(c if c.isalnum() or c in "_-./ " else "_" for c in text)


def best_entry(table: dict) -> dict | None:
    """The setting of a results table (platform.sweep.results.build_table) with the best mean
    of its primary metric, by its mode; None when no setting has one."""
    primary, sign = table["primary"], (1.0 if table.get("mode", "max") == "max" else -1.0)
    scored = [e for e in table["settings"] if primary in e["estimates"]]
    return max(scored, key=lambda e: sign * e["estimates"][primary]["mean"]) if scored else None


def summary_metrics(table: dict) -> dict[str, float]:
    """The parent run's few metrics: the best setting's mean of the primary metric (with its
    interval) and the difference the design could detect; the full table is an artifact."""
    primary, out = table["primary"], {}
    best = best_entry(table)
    if best is not None:
        e = best["estimates"][primary]
        out.update({mlflow_key(f"{primary}/best_{part}"): e[part] for part in ("mean", "lo", "hi")})
    if table.get("detectable") is not None:
        out[mlflow_key(f"{primary}/detectable_difference")] = table["detectable"]
    return out


def summary_tags(table: dict) -> dict[str, str]:
    """The parent run's tags naming the best and the reference setting (the runs table can
    show them as columns)."""
    best = best_entry(table)
    tags = {"sweep.primary": table["primary"], "sweep.reference": str(table.get("reference"))}
    if best is not None:
        tags["sweep.best"] = best["label"]
    return tags
