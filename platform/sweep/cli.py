"""The sweep CLI: `python -m platform.sweep sweeps/<x>.yaml [--base configs/<y>.yaml] [--set ...]`.

A sweep file is plain data: a base config, the metric, a search (`grid` over every listed
value x seeds, or `optuna` over ranges) and the params. Trials run through Ray Tune; each one
trains, evaluates and becomes an MLflow child run of the sweep's parent run. At the end the
sweep prints and logs a table (each setting's mean with its 95 % interval, its difference from
the reference setting, Holm-corrected p and a verdict; with `sequential: {round_chains,
max_chains}`, the chains each setting ran and why it stopped) and a bar plot, and registers the best
trial as model `sweep-<name>@champion`. Re-running the same command resumes
(platform/sweep/driver.py); a sweep that did not finish exits 1.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from platform import benchmarks
from platform.cli import add_cluster_args, apply_cluster_args, parse_seeds
from platform.config import ConfigError, build_config, config_layers
from platform.sweep.driver import default_sweep_dir, run_sweep
from platform.sweep.spec import load_sweep, variant_settings
from platform.sweep.trials import TrialPlan, fmt, plan_trials, split_eval_time_params


def _print_plans(plans: list[TrialPlan], sweep_dir: Path, model_cfg) -> None:
    """Dry run: every trial, where it runs, and which trials share a training run."""
    print(f"{len(plans)} trials:")
    for i, plan in enumerate(plans):
        shown = ", ".join(f"{k}={fmt(v)}" for k, v in plan.params.items())
        print(f"  {i:3d}  {shown}  seed={plan.seed}   -> {sweep_dir / 'trials' / plan.key}")
    shared = [p for p in plans if p.train_key]
    if shared:
        params = sorted({k for p in shared for k in split_eval_time_params(p.params, model_cfg)[1]})
        dirs = sorted({sweep_dir / "train" / p.train_key for p in shared})
        print(f"{len(shared)} of {len(plans)} trials change only sampling ({', '.join(params)}): "
              f"they evaluate {len(dirs)} shared training run(s) instead of training:")
        for d in dirs:
            print(f"       {d}")


def main(argv: list[str] | None = None) -> int:
    """CLI entry point."""
    parser = argparse.ArgumentParser(prog="python -m platform.sweep", description=__doc__)
    parser.add_argument("sweep", help="sweeps/<x>.yaml")
    parser.add_argument("--base", help="run the same ablation on another base config")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override the base config for every trial")
    parser.add_argument("--dry-run", action="store_true", help="print the trials and exit")
    parser.add_argument("--out", help="sweep directory (default runs/sweeps/<name>)")
    parser.add_argument("--seeds", help="comma-separated seeds replacing the file's, e.g. 0,1,2")
    parser.add_argument("--cpu-per-trial", type=float, help="CPUs each trial reserves (default: the file's)")
    parser.add_argument("--publish", metavar="FILE", help="also write the results table, with the command, "
                        "commit, date and wall time, to FILE (e.g. results/default_sweep.md)")
    add_cluster_args(parser, "the trials")
    args = parser.parse_args(argv)
    try:
        spec = load_sweep(args.sweep)
        if args.cpu_per_trial:
            spec = dataclasses.replace(spec, cpu_per_trial=args.cpu_per_trial)
        if args.seeds:
            spec = dataclasses.replace(spec, search=dataclasses.replace(spec.search, seeds=parse_seeds(args.seeds)))
        base_path = args.base or spec.base
        base_layers = config_layers(base_path, args.overrides + apply_cluster_args(args))
        base_cfg = benchmarks.finalize(build_config(base_layers))
        plans = plan_trials(spec, base_layers, args.sweep)
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    sweep_dir = Path(args.out) if args.out else default_sweep_dir(spec, base_cfg)
    if args.dry_run:
        print(f"sweep {spec.name}: base {base_path}, metric {spec.metric.name} ({spec.metric.mode}), "
              f"search {spec.search.algorithm}")
        if spec.sequential.enabled:
            print(f"sequential: each trial evaluates {spec.sequential.round_chains} chains, then the "
                  f"open settings {spec.sequential.round_chains} more per seed per round, up to "
                  f"{spec.sequential.max_chains}")
        if plans:
            _print_plans(plans, sweep_dir, base_cfg.model)
            for key, table in variant_settings(spec).items():
                for name, settings in table.items():
                    print(f"       {key}={name}: " + ", ".join(f"{k}={fmt(v)}" for k, v in settings.items()))
        else:
            print(f"{spec.search.num_samples} optuna trials, seeds {list(spec.search.seeds)}, over:")
            for key, dist in spec.params.items():
                print(f"  {key}: {dist}")
        return 0
    from platform.locks import DirLockedError
    from platform.tracking import TrackingUnavailable

    try:
        out = run_sweep(spec, base_layers, args.sweep, sweep_dir, base_cfg, plans)
    except (DirLockedError, TrackingUnavailable) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if out["trials_ok"] < out["trials_expected"]:
        # an interrupted (Ctrl-C) or partly failed sweep is resumed by the same command; its
        # partial table is not a result to publish
        print(f"[sweep] {out['trials_ok']} of {out['trials_expected']} trials finished; rerun the same "
              "command to resume" + ("; nothing published" if args.publish else ""), file=sys.stderr)
        return 1
    if args.publish:
        from platform.publish import command_line, publish

        publish(args.publish, f"Sweep `{spec.name}` ({spec.description or args.sweep})", out["text"],
                command_line(), out["wall_s"])
    return 0
