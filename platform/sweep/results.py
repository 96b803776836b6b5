"""The results of a sweep: one row per setting, mean and spread of each metric over its runs."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from platform.sweep.trials import fmt


def aggregate(rows: list[dict], param_keys: list[str]) -> list[dict]:
    """Group trial results by setting; mean and std (population, over seeds) per metric."""
    groups: dict[tuple, list[dict]] = {}
    for row in rows:
        groups.setdefault(tuple(fmt(row["params"].get(k)) for k in param_keys), []).append(row)
    table = []
    for setting, members in groups.items():
        entry: dict[str, Any] = {"setting": dict(zip(param_keys, setting, strict=True)),
                                 "n": len(members), "seeds": [m["seed"] for m in members]}
        metric_names = sorted({k for m in members for k, v in m["metrics"].items()
                               if isinstance(v, int | float) and not isinstance(v, bool)})
        for name in metric_names:
            vals = [m["metrics"][name] for m in members if name in m["metrics"]]
            mean = sum(vals) / len(vals)
            std = math.sqrt(sum((v - mean) ** 2 for v in vals) / len(vals))
            entry[name] = (mean, std)
        table.append(entry)
    return table


def format_table(table: list[dict], param_keys: list[str], metrics: list[str]) -> str:
    """A markdown table: one row per setting, `mean ± std` per metric."""
    head = ["setting"] + ["n"] + [m.replace("eval/", "") for m in metrics]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for entry in table:
        setting = ", ".join(f"{k.split('.')[-1]}={v}" for k, v in entry["setting"].items()) or "base"
        cells = [setting, str(entry["n"])]
        for m in metrics:
            cells.append(f"{entry[m][0]:.3f} ± {entry[m][1]:.3f}" if m in entry else "-")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot_table(table: list[dict], metric: str, path: Path) -> None:
    """A bar plot of `metric` (mean with std error bars) per setting."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = [", ".join(f"{k.split('.')[-1]}={v}" for k, v in e["setting"].items()) or "base"
              for e in table]
    means = [e.get(metric, (0.0, 0.0))[0] for e in table]
    stds = [e.get(metric, (0.0, 0.0))[1] for e in table]
    fig, ax = plt.subplots(figsize=(max(4, 1.6 * len(labels)), 3.5))
    ax.bar(range(len(labels)), means, yerr=stds, capsize=4, color="#4c72b0")
    ax.set_xticks(range(len(labels)), labels, rotation=20, ha="right")
    ax.set_ylabel(metric)
    ax.set_title(path.stem)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def mlflow_key(text: str) -> str:
    """`text` with the characters MLflow metric names may not hold replaced."""
    return "".join(c if c.isalnum() or c in "_-./ " else "_" for c in text)
