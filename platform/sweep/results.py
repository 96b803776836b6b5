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


def format_table(table: dict, metrics: list[str], comparisons: bool = True) -> str:
    """The markdown table (with the comparison columns and reading notes, or without)."""
    primary = table["primary"]
    short = primary.replace("eval/", "")
    head = ["setting", "n (seeds x units)"] + [m.replace("eval/", "") for m in metrics]
    head += [f"Δ {short} vs reference", "p (Holm)", "verdict"] if comparisons else []
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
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
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + ("\n\n" + notes(table) if comparisons else "")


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


def summary_metrics(table: dict, metrics: list[str]) -> dict[str, float]:
    """The table's numbers as MLflow metrics of the sweep's parent run."""
    out: dict[str, float] = {}
    for entry in table["settings"]:
        label = entry["label"]
        for m in metrics:
            e = entry["estimates"].get(m)
            if e:
                for part in ("mean", "lo", "hi"):
                    out[mlflow_key(f"{m}/{label}/{part}")] = e[part]
        if entry["comparison"]:
            for part in ("diff", "lo", "hi", "p_holm"):
                out[mlflow_key(f"{table['primary']}/{label}/vs_ref_{part}")] = entry["comparison"][part]
    if table.get("detectable") is not None:
        out[mlflow_key(f"{table['primary']}/detectable_difference")] = table["detectable"]
    return out
