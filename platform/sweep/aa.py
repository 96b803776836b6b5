"""The A/A check of a finished sweep: the seeds of one setting split into two groups and
compared by the one verdict rule, as if they were two settings. The two groups are the same
setting, so a calibrated rule reads "no detectable difference" (a false "better"/"worse"
comes at most alpha of the time, docs/statistics.md); beside it, each pair of single seeds as
the rule reports a one-seed comparison: chain-level numbers about two trained policies, which
is what the old within-seed test called a verdict.

    python -m platform.sweep.aa runs/sweeps/aa_seeds [--publish results/aa_seeds.md]

Reads `<sweep>/results.json` (every finished trial's per-chain units); needs a setting with at
least 4 seeds (2 per group, the fewest the rule judges).
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from pathlib import Path

from platform import stats
from platform.sweep.results import build_table, format_table
from platform.sweep.spec import setting_label

GROUP = "seeds"  # the pseudo-parameter that names a group of seeds


def seed_groups(seeds: list[int]) -> tuple[list[int], list[int]]:
    """Two interleaved halves of the sorted seeds (0,2,... and 1,3,...): neither group gets
    all the early or all the late seeds."""
    ordered = sorted(seeds)
    return ordered[0::2], ordered[1::2]


def aa_tables(rows: list[dict], primary: str, mode: str, metrics: list[str]) -> list[dict]:
    """Per setting with >= 4 seeds: {"label", "groups", "table"} (the two groups compared by
    build_table, so by `platform.stats.verdicts`) and "pairs" (each pair of single seeds)."""
    by_setting: dict[str, list[dict]] = {}
    for row in rows:
        keys = sorted(row["params"])
        by_setting.setdefault(setting_label(row["params"], keys), []).append(row)
    out = []
    for label, group_rows in by_setting.items():
        seeds = sorted({r["seed"] for r in group_rows})
        if len(seeds) < 4:
            continue
        a, b = seed_groups(seeds)
        names = {s: ",".join(map(str, g)) for g in (a, b) for s in g}
        pseudo = [{**r, "params": {GROUP: names[r["seed"]]}} for r in group_rows]
        # a metric is a rate when every unit is 0 or 1 (LIBERO success), else a count (avg_len)
        counts = tuple(m for m in metrics
                       if any(v not in (0, 1) for r in group_rows for v in r["units"].get(m, [])))
        table = build_table(pseudo, [GROUP], metrics, primary, mode, {GROUP: names[a[0]]}, counts)
        per_seed = {r["seed"]: r["units"].get(primary, []) for r in group_rows}
        pairs = []
        for s, t in itertools.combinations(seeds, 2):
            c = stats.compare([per_seed[s]], [per_seed[t]])
            pairs.append({"seeds": (s, t), "diff": c.diff, "lo": c.lo, "hi": c.hi, "p": c.p})
        out.append({"label": label, "groups": (a, b), "table": table, "pairs": pairs})
    return out


def format_aa(result: dict, metrics: list[str]) -> str:
    """The A/A table of one setting and its single-seed pairs, as markdown."""
    a, b = result["groups"]
    short = result["table"]["primary"].replace("eval/", "")
    lines = [f"Setting `{result['label']}`: seeds {a} against seeds {b}, the same setting (A/A).", "",
             format_table(result["table"], metrics), "",
             f"Single seeds against each other ({short}, chains only: each row compares two trained "
             "policies, so it is no verdict about the setting; a p below 0.05 here is what a test "
             "within seeds called \"better\"):", "",
             f"| seeds | Δ {short} [95 % CI over chains] | p (chains) |", "|---|---|---|"]
    for pair in result["pairs"]:
        s, t = pair["seeds"]
        lines.append(f"| {s} vs {t} | {pair['diff']:+.3f} [{pair['lo']:+.2f}, {pair['hi']:+.2f}] | "
                     f"{stats.fmt_p(pair['p'])} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Print (and with --publish, write) the A/A tables of a finished sweep."""
    from platform.publish import command_line, publish

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sweep_dir", help="a sweep's directory (runs/sweeps/<name>)")
    ap.add_argument("--publish", help="also write the tables, with command and commit, to this file")
    args = ap.parse_args(argv)
    path = Path(args.sweep_dir) / "results.json"
    if not path.is_file():
        print(f"error: {path}: no results.json (run the sweep to its end first)", file=sys.stderr)
        return 2
    saved = json.loads(path.read_text())
    table = saved["table"]
    primary, mode = table["primary"], table["mode"]
    metrics = [primary] + [m for m in ("eval/sr_1",) if any(m in r["units"] for r in saved["rows"])]
    results = aa_tables(saved["rows"], primary, mode, metrics)
    if not results:
        print(f"error: {path}: no setting has 4 or more seeds (an A/A split needs 2 per group)",
              file=sys.stderr)
        return 2
    text = "\n\n".join(format_aa(r, metrics) for r in results)
    print(text)
    if args.publish:
        md = path.parent / "results.md"  # its first line names the sweep ("# <name>")
        name = md.read_text().splitlines()[0].lstrip("# ").strip() if md.is_file() else path.parent.name
        publish(args.publish, f"A/A check of sweep `{name}`", text, command_line(), None)
    return 0


if __name__ == "__main__":
    sys.exit(main())
