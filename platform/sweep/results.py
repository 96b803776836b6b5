"""The results of a sweep: one row per setting, each metric's mean with its 95 % interval, the
primary metric's difference to the reference setting with a Holm-corrected p-value and a
verdict, and the difference the design could detect (platform/stats.py)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from platform import stats
from platform.sweep.spec import setting_label


def build_table(rows: list[dict], param_keys: list[str], metrics: list[str], primary: str,
                mode: str, reference: dict[str, Any] | None, counts: tuple[str, ...] = ()) -> dict:
    """Group the runs (one per setting and seed, with per-unit values) by setting and compute
    every setting's estimates and the comparisons against the reference setting.

    `reference` names the reference setting's params (None: the first setting); `counts` are
    the metrics whose units are counts rather than successes (no Wilson interval)."""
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
    comparisons = stats.compare_all(per_metric[primary], ref_label, mode) if primary in per_metric else {}
    for label, e in groups.items():
        estimates = {m: stats.estimate(g[label], rate=m not in counts).as_dict() for m, g in per_metric.items()
                     if any(len(x) for x in g[label])}
        table.append({"label": label, "setting": e["setting"], "seeds": e["seeds"],
                      "units": sum(len(u.get(primary, [])) for u in e["units"]),
                      "estimates": estimates, "reference": label == ref_label,
                      "comparison": comparisons[label].as_dict() if label in comparisons else None})
    ses = sorted(c.se for c in comparisons.values() if math.isfinite(c.se) and c.se > 0)
    detectable = (stats.detectable_difference(ses[len(ses) // 2], len(comparisons)) if ses else None)
    return {"settings": table, "reference": ref_label, "primary": primary, "mode": mode,
            "comparisons": len(comparisons), "detectable": detectable}


def table_cells(table: dict, metrics: list[str], comparisons: bool = True) -> tuple[list[str], list[list[str]]]:
    """The header and the rows of the results table as text cells (markdown and HTML share them)."""
    short = table["primary"].replace("eval/", "")
    head = ["setting", "n (seeds x units)"] + [m.replace("eval/", "") for m in metrics]
    head += [f"Δ {short} vs reference", "p (Holm)", "verdict"] if comparisons else []
    rows = []
    for entry in table["settings"]:
        cells = [entry["label"], f"{entry['units']} ({len(entry['seeds'])} x {entry['units'] // max(1, len(entry['seeds']))})"]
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
    cols: dict[str, list] = {"setting": [], "seeds": [], "units": []}
    for m in metrics:
        cols.update({f"{m} mean": [], f"{m} lo": [], f"{m} hi": []})
    cols.update({"diff vs reference": [], "p (Holm)": [], "verdict": []})
    for entry in table["settings"]:
        cols["setting"].append(entry["label"])
        cols["seeds"].append(len(entry["seeds"]))
        cols["units"].append(entry["units"])
        for m in metrics:
            e = entry["estimates"].get(m) or {}
            for part in ("mean", "lo", "hi"):
                cols[f"{m} {part}"].append(e.get(part))
        c = entry["comparison"] or {}
        cols["diff vs reference"].append(None if entry["reference"] else c.get("diff"))
        cols["p (Holm)"].append(None if entry["reference"] else c.get("p_holm"))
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
    """How to read the table: what n counts, the intervals, the test and the detectable size."""
    short = table["primary"].replace("eval/", "")
    text = ("n = seeds x evaluation units (chains or episodes). Brackets: 95 % intervals, a "
            "hierarchical bootstrap over seeds, then units within a seed; a rate's interval is at "
            "least Wilson's over all its units (Wilson's alone for a single seed).")
    if table.get("comparisons"):
        text += (f" Δ and p: each setting against the reference ({table['reference']}), paired "
                 f"over the same evaluation chains, a permutation test within seeds, Holm-corrected "
                 f"over {table['comparisons']} comparison(s); verdicts at alpha = {stats.ALPHA}.")
        if table.get("detectable") is not None:
            text += (f" This design detects a difference in {short} of about "
                     f"{table['detectable']:.2f} with {stats.POWER:.0%} power; a smaller true "
                     f"effect can read \"no detectable difference\".")
        else:
            text += (f" No setting's {short} varied, so the detectable difference cannot be "
                     f"sized: evaluate more chains or seeds.")
        if max((len(e["seeds"]) for e in table["settings"]), default=0) == 1:
            # the permutation test holds each trained policy fixed (platform/stats.py), so with
            # one seed nothing of training's own noise is in p
            text += (" With one training seed per setting, p and the verdicts compare these "
                     "trained policies on these chains only: training noise (another seed, or "
                     "another CPU's float rounding) is not in them, so they do not yet compare "
                     "the settings; add seeds (`search.seeds`) for that.")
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
