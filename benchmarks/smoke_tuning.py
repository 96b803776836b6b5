"""The measurements behind the smoke preset's settings: one training per change, one seed, 50
chains each, first-instruction success and average length with 95 % intervals.

    python -m benchmarks.smoke_tuning --out runs/smoke_tuning              # train and evaluate all
    python -m benchmarks.smoke_tuning --out runs/smoke_tuning --publish results/smoke_tuning.md [--jobs 2]

Each row is `python -m platform.train configs/playtable_smoke.yaml --set <its overrides>`;
the first row is the preset before these changes. With `--out` pointing at finished runs
(`<out>/<row>/playtable_smoke/seed0/eval.json`), rows that are done are read, not rerun.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

OLD = ["data.collect.frames_train=6000", "train.max_steps=800", "train.lr=3e-4",
       "eval.max_steps_per_task=180"]
ROWS: list[tuple[str, str, list[str]]] = [
    ("base", "the earlier preset: 6,000 frames, 800 steps, lr 3e-4, 180 steps per instruction", OLD),
    ("lang05", "+ 5 % language labels (instead of 1 %)", OLD + ["data.collect.lang_fraction=0.05"]),
    ("s2000", "+ 2,000 steps", OLD + ["train.max_steps=2000"]),
    ("f24k", "+ 24,000 frames", OLD + ["data.collect.frames_train=24000"]),
    ("f24k_lr1e3", "+ 24,000 frames, lr 1e-3", OLD + ["data.collect.frames_train=24000", "train.lr=1e-3"]),
    ("X2", "+ 24,000 frames, lr 2e-3", OLD + ["data.collect.frames_train=24000", "train.lr=2e-3"]),
    ("X4", "+ 24,000 frames, lr 4e-3", OLD + ["data.collect.frames_train=24000", "train.lr=4e-3"]),
    ("X1", "+ 24,000 frames, lr 1e-3, 1,200 steps, 360 steps per instruction",
     OLD + ["data.collect.frames_train=24000", "train.lr=1e-3", "train.max_steps=1200",
            "eval.max_steps_per_task=360"]),
    ("X3", "+ 24,000 frames, lr 2e-3, 1,200 steps, 360 steps per instruction (the preset before 900 steps)",
     ["train.max_steps=1200"]),
    ("X2_360", "+ 24,000 frames, lr 2e-3, 360 steps per instruction (800 steps)",
     OLD + ["data.collect.frames_train=24000", "train.lr=2e-3", "eval.max_steps_per_task=360"]),
    ("X5", "+ 24,000 frames, lr 2e-3, 900 steps, 360 steps per instruction (the preset now)", []),
]


def run_row(out: Path, key: str, overrides: list[str]) -> Path:
    """Train and evaluate one row (skipped when its eval.json exists); returns eval.json."""
    result = out / key / "playtable_smoke" / "seed0" / "eval.json"
    if not result.is_file():
        from platform.publish import code_version

        (out / f"{key}.commit").write_text(code_version(mark_dirty=True) + "\n")
        sets = [*overrides, "train.num_threads=1", "eval.num_chains=50", f"output_dir={out / key}",
                f"tracking.uri=sqlite:///{out / key}.db"]
        cmd = [sys.executable, "-m", "platform.train", "configs/playtable_smoke.yaml"]
        subprocess.run(cmd + [a for s in sets for a in ("--set", s)], check=True)
    return result


def table(out: Path) -> str:
    """The markdown table of every row's results."""
    from platform import stats
    from platform.benchmarks.calvin_chains import chain_units

    lines = ["| change (1 seed, 50 chains each) | n | first instruction [95 % CI] | avg. length [95 % CI] | run at |",
             "|---|---|---|---|---|"]
    for key, label, _ in ROWS:
        details = json.loads((out / key / "playtable_smoke" / "seed0" / "eval.json").read_text())["details"]
        units = chain_units(details)
        sr1 = stats.estimate([units["eval/sr_1"]])
        length = stats.estimate([units["eval/avg_len"]], rate=False)
        commit = out / f"{key}.commit"
        at = f"`{commit.read_text().strip()[:7]}`" if commit.is_file() else "-"
        lines.append(f"| {label} | {len(details)} | {stats.fmt_estimate(sr1, 2)} | {stats.fmt_estimate(length, 2)} "
                     f"| {at} |")
    return "\n".join(lines) + ("\n\nIntervals: Wilson's for the rate, a bootstrap over chains for the length "
                               "(platform/stats.py). One seed per row: a row's interval is about chains, "
                               "not about training seeds. Run at: the commit a row was trained at (-: "
                               "before rows recorded it, the first tuning's commits 9719b84 to c0835e3).")


def main(argv: list[str] | None = None) -> int:
    """CLI entry point."""
    parser = argparse.ArgumentParser(prog="python -m benchmarks.smoke_tuning", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="runs/smoke_tuning", help="where the rows' runs live")
    parser.add_argument("--publish", metavar="FILE", help="write the table (with provenance) to FILE")
    parser.add_argument("--jobs", type=int, default=1, help="rows trained side by side (one thread each)")
    args = parser.parse_args(argv)
    out = Path(args.out).resolve()
    t0 = time.time()
    todo = [(key, overrides) for key, _, overrides in ROWS
            if not (out / key / "playtable_smoke" / "seed0" / "eval.json").is_file()]
    with ThreadPoolExecutor(max(1, args.jobs)) as pool:
        ran = list(pool.map(lambda row: run_row(out, *row), todo))
    text = table(out)
    print(text)
    if args.publish:
        from platform.publish import command_line, publish

        publish(args.publish, "How the smoke preset's settings were chosen", text, command_line(),
                time.time() - t0 if ran else None)
    return 0


if __name__ == "__main__":
    sys.exit(main())
