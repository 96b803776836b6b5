"""The pipeline report: one HTML page and the same content as markdown, plus PNG plots.

Tables: this night's results per stage (seed mean and std) beside the paper's numbers
(`platform/paper_results.yaml`), the regression verdicts of the compare stage, and the
paper's effects (e.g. with vs without auxiliary losses) next to ours. Plots: training-loss
curves per stage (seed mean) and each metric across nights. The HTML embeds its images, so
the page alone is the artifact.
"""

from __future__ import annotations

import base64
import html
import time
from pathlib import Path

from platform import stats
from platform.files import atomic_write_text
from platform.pipeline.compare import (
    load_paper_tables,
    paper_column,
    paper_row,
    seed_runs,
)


def _fmt(value, digits: int = 3) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def cell(values_by_seed: list[list[float]], rate: bool) -> str:
    """`mean [lo, hi]` of one metric (platform/stats.py), or `-` without values."""
    if not any(len(v) for v in values_by_seed):
        return "-"
    return stats.fmt_estimate(stats.estimate(values_by_seed, rate=rate))


def results_table(tracker, spec, run_id: str, stages: list[str], metrics: list[str],
                  units: dict[str, list[dict]] | None = None, counts: tuple[str, ...] = ()) -> tuple[list, list]:
    """Header and rows: stage, policy, n (seeds x chains), `mean [95 % CI]` per metric from the
    stage's per-chain outcomes (`units`: stage -> per-seed unit dicts; without them, over the
    seeds' values), and the paper's reference."""
    tables = load_paper_tables()
    head = (["stage", "policy", "n (seeds x chains)"] + [m.split("/")[-1] for m in metrics]
            + ["paper (same columns)", "paper table"])
    rows = []
    for stage in stages:
        mine = [r for r in seed_runs(tracker, spec.name, stage) if r.data.tags.get("pipeline_run_id") == run_id]
        label = spec.stage(stage).params.get("label")
        per_seed = (units or {}).get(stage)
        n = (f"{len(per_seed)} x {len(per_seed[0].get(metrics[0], []))}" if per_seed
             else f"{len(mine)} seeds")
        cells = [f"{stage}: {label}" if label else stage,
                 mine[0].data.tags.get("policy", "-") if mine else "-", n]
        for metric in metrics:
            if per_seed:
                cells.append(cell([u.get(metric, []) for u in per_seed], metric not in counts))
            else:
                cells.append(cell([[r.data.metrics[metric]] for r in mine if metric in r.data.metrics], False))
        ref = spec.stage(stage).params.get("paper")
        if ref:
            prow = paper_row(ref, tables)
            shown = [f"{paper_column(m)}={_fmt(prow[paper_column(m)], 3)}" for m in metrics
                     if paper_column(m) in prow]
            keys = ", ".join(f"{k}={prow[k]}" for k in tables[prow["table"]]["keys"])
            cells += ["; ".join(shown) or "-", f"{prow['table']} ({keys})"]
        else:
            cells += ["-", "-"]
        rows.append(cells)
    return head, rows


def regression_table(compare: dict) -> tuple[list, list]:
    """Header and rows of the compare stage's verdicts."""
    head = ["stage", "metric", "tonight", "reference", "band", "nights", "verdict", "paper"]
    rows = []
    for r in compare.get("rows", []):
        ci = (f"[{r['current_lo']:.2f}, {r['current_hi']:.2f}]" if r.get("current_lo") is not None else "")
        rows.append([r["stage"], r["metric"], f"{r['current_mean']:.3f} {ci} (n={r['n']} seeds)",
                     _fmt(r.get("reference")), _fmt(r.get("band")), str(r.get("nights", 0)),
                     r["status"], _fmt(r.get("paper"))])
    return head, rows


def effects_table(compare: dict) -> tuple[list, list]:
    """Header and rows: each configured effect, ours beside the paper's."""
    head = ["better", "worse", "metric", "ours (difference) [95 % CI]", "p (Holm)", "paper (difference)",
            "verdict"]
    rows = []
    for e in compare.get("effects", []):
        ours = _fmt(e.get("ours"))
        if e.get("lo") is not None and e["lo"] == e["lo"]:  # not nan
            ours += f" [{e['lo']:+.2f}, {e['hi']:+.2f}]"
        rows.append([e["better"], e["worse"], e["metric"], ours, stats.fmt_p(e.get("p_holm", float("nan"))),
                     _fmt(e.get("paper")), e["status"]])
    return head, rows


def plot_training_curves(tracker, spec, run_id: str, stages: list[str], path: Path,
                         metric: str = "train/loss") -> bool:
    """Seed-mean training curve of each stage; False when no stage logged `metric`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 3.6))
    drawn = False
    for stage in stages:
        mine = [r for r in seed_runs(tracker, spec.name, stage) if r.data.tags.get("pipeline_run_id") == run_id]
        by_step: dict[int, list[float]] = {}
        for run in mine:
            source = run.data.tags.get("reused_from") or run.info.run_id  # reused: the original curve
            for m in tracker.client.get_metric_history(source, metric):
                by_step.setdefault(m.step, []).append(m.value)
        if by_step:
            steps = sorted(by_step)
            ax.plot(steps, [sum(by_step[s]) / len(by_step[s]) for s in steps], marker=".", label=stage)
            drawn = True
    ax.set_xlabel("step")
    ax.set_ylabel(metric)
    ax.set_title(f"{spec.name}: {metric} (mean over seeds)")
    if drawn:
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return drawn


def plot_nights(compare: dict, path: Path) -> bool:
    """Each compared metric across nights (tonight last); False when there is nothing to draw."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    series = compare.get("series", {})
    if not series:
        return False
    fig, ax = plt.subplots(figsize=(6.5, 3.6))
    for key, points in series.items():
        ax.plot(range(-len(points) + 1, 1), [p["mean"] for p in points], marker="o", label=key.replace("|", " "))
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("night (0 = tonight)")
    ax.set_ylabel("seed mean")
    ax.set_title("metrics across nights")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return True


def _md_table(head: list, rows: list) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def _html_table(head: list, rows: list, flag_col: int | None = None) -> str:
    out = ["<table>", "<tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in head) + "</tr>"]
    for row in rows:
        cls = ' class="bad"' if flag_col is not None and row[flag_col] in ("REGRESSION", "disagrees", "contradicted") else ""
        out.append(f"<tr{cls}>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in row) + "</tr>")
    out.append("</table>")
    return "\n".join(out)


CSS = """body{font-family:system-ui,sans-serif;margin:2em;max-width:1200px;color:#222}
table{border-collapse:collapse;margin:0.5em 0 1.5em}th,td{border:1px solid #bbb;padding:4px 8px;
font-size:13px;text-align:left}th{background:#eef}tr.bad td{background:#fdd}
.ok{color:#060}.alarm{color:#b00}img{max-width:100%;border:1px solid #ddd}"""


def scorecard_table(card: dict) -> tuple[list, list]:
    """Header and rows of the reproduction scorecard."""
    head = ["claim", "treatment vs control", "paper Δ", "ours Δ [95 % CI]", "n", "p (Holm)", "verdict"]
    rows = []
    for r in card.get("rows", []):
        c = stats.Comparison(**{**r["comparison"], "p_holm": r["p_holm"]})
        verdict = r["verdict"]
        if verdict == "not detected" and r["detectable"] == r["detectable"]:  # not nan
            verdict += f" (detectable: {r['detectable']:.2f})"
        rows.append([f"{r['text']} ({r['metric'].replace('eval/', '')} {r['direction']})",
                     f"{r['treatment']} vs {r['control']}",
                     "-" if r["paper_difference"] is None else f"{r['paper_difference']:+.2f}",
                     stats.fmt_diff(c, 2), f"{r['treatment_estimate']['units']} / {r['control_estimate']['units']}",
                     stats.fmt_p(c.p_holm), verdict])
    return head, rows


def write_report(tracker, spec, run_id: str, stages: list[str], compare: dict | None, out_dir: Path,
                 params: dict, default_metrics: list[str], units: dict[str, list[dict]] | None = None,
                 counts: tuple[str, ...] = (), scorecard: dict | None = None) -> tuple[Path, Path]:
    """Write `report.html`, `report.md` and their plots into `out_dir`; return both pages. The
    columns are the stage's `metrics`, else `default_metrics` (the benchmark's table); the
    scorecard, when given, comes first."""
    out_dir.mkdir(parents=True, exist_ok=True)
    metrics = params.get("metrics") or default_metrics
    title = params.get("title") or f"Pipeline {spec.name}"
    run = tracker.client.get_run(run_id)
    when = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime(run.info.start_time / 1000))
    code = run.data.tags.get("code_version", "unknown")
    sections: list[tuple[str, str, tuple | None, int | None]] = []
    if scorecard:
        from platform.pipeline.scorecard import format_card

        note = format_card(scorecard).rsplit("\n\n", 1)[1]
        sections.append(("Reproduction scorecard", note, scorecard_table(scorecard), 6))
    sections.append(("Results tonight, beside the paper",
                     "n = seeds x chains; brackets: 95 % intervals, a t interval on the seed means "
                     "(k - 1 df for k seeds: the training seed is the unit of replication); with one "
                     "seed, that trained policy's chains' interval; a rate's at least Wilson's over "
                     "all chains.",
                     results_table(tracker, spec, run_id, stages, metrics, units, counts), None))
    n_reg = 0
    if compare:
        head, rows = regression_table(compare)
        n_reg = sum(r["regression"] for r in compare.get("rows", []))
        note = (f"A metric regresses when tonight's seed mean is below the mean of the last "
                f"{compare['history']} nights by more than max({compare['k']} x seed std, "
                f"{compare['min_band']}).")
        sections.append(("Regressions against earlier nights", note, (head, rows), 6))
        if compare.get("effects"):
            sections.append(("Effects: ours vs the paper",
                             "Ours: Welch's t on the two stages' seed means, Holm over the effects "
                             "(platform.stats.verdicts); agrees / disagrees at Holm p < 0.05 on the "
                             "paper's side / the other, else within noise; one seed in a stage: no "
                             "verdict about settings.", effects_table(compare), 6))
    plots = []
    curve = out_dir / "training_curves.png"
    if plot_training_curves(tracker, spec, run_id, stages, curve):
        plots.append(("Training loss", curve))
    if compare and plot_nights(compare, out_dir / "nights.png"):
        plots.append(("Across nights", out_dir / "nights.png"))

    summary = (f"{n_reg} regression(s)" if compare else "no compare stage")
    md = [f"# {title}", "", f"Pipeline run `{run_id}` started {when}, commit `{code}`: **{summary}**.", ""]
    body = [f"<h1>{html.escape(title)}</h1>",
            f"<p>Pipeline run <code>{run_id}</code> started {when}, commit <code>{html.escape(code)}</code>: "
            f"<b class=\"{'alarm' if n_reg else 'ok'}\">{summary}</b>.</p>"]
    for heading, note, (head, rows), flag in sections:
        md += [f"## {heading}", "", note, "", _md_table(head, rows), ""] if note else \
              [f"## {heading}", "", _md_table(head, rows), ""]
        body += [f"<h2>{html.escape(heading)}</h2>"] + ([f"<p>{html.escape(note)}</p>"] if note else [])
        body.append(_html_table(head, rows, flag))
    for heading, path in plots:
        md += [f"## {heading}", "", f"![{heading}]({path.name})", ""]
        data = base64.b64encode(path.read_bytes()).decode()
        body += [f"<h2>{html.escape(heading)}</h2>", f'<img alt="{html.escape(heading)}" src="data:image/png;base64,{data}">']
    md_path, html_path = out_dir / "report.md", out_dir / "report.html"
    atomic_write_text(md_path, "\n".join(md) + "\n")
    page = (f"<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\"><title>{html.escape(title)}</title>"
            f"<style>{CSS}</style></head><body>\n" + "\n".join(body) + "\n</body></html>\n")
    atomic_write_text(html_path, page)
    return html_path, md_path
