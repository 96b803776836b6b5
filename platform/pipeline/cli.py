"""Run a multi-stage pipeline: `python -m platform.pipeline pipelines/<x>.yaml [--set ...]`.

A pipeline file is a list of named stages (`train`, `evaluate`, `sweep`, `compare`, `report`)
with explicit `inputs` (platform/pipeline/spec.py), run or resumed in order by the runner
(platform/pipeline/runner.py). `python -m platform.pipeline schedule pipelines/<x>.yaml --at
02:00` installs a cron entry (platform/pipeline/schedule.py); `--list` and `--remove` manage them.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from platform.cli import add_cluster_args, parse_seeds
from platform.config import ConfigError
from platform.pipeline.runner import PipelineRunner, default_out_dir
from platform.pipeline.spec import StageResult, load_pipeline
from platform.tracking import TrackingUnavailable


def publish_scorecard(runner: PipelineRunner, dest: str) -> None:
    """Publish the pipeline's scorecard stage (its table) with the sum of the stages' wall times."""
    import json

    from platform.pipeline.scorecard import format_card
    from platform.publish import command_line, publish

    cards = [s for s in runner.spec.stages if s.kind == "scorecard"]
    if not cards:
        raise ConfigError(f"{runner.spec.source}: --publish needs a scorecard stage")
    card = json.loads(Path(runner.recorded(cards[0].name).outputs["result"]).read_text())
    wall = sum((runner.recorded(s.name) or StageResult("", {})).wall_s for s in runner.spec.stages)
    title = cards[0].params.get("title") or f"Scorecard of {runner.spec.name}"
    publish(dest, title, format_card(card), command_line(), wall)


def main(argv: list[str] | None = None) -> int:
    """CLI entry point (`schedule` as first argument manages cron entries)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "schedule":
        from platform.pipeline.schedule import main as schedule_main

        return schedule_main(argv[1:])
    parser = argparse.ArgumentParser(prog="python -m platform.pipeline", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("pipeline", help="pipelines/<x>.yaml")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override the config of every train/evaluate/sweep stage")
    parser.add_argument("--only", metavar="STAGE", help="run (retry) this stage alone")
    parser.add_argument("--force", action="append", default=[], metavar="STAGE",
                        help="rerun this stage from scratch even if unchanged")
    parser.add_argument("--out", help="pipeline directory (default runs/pipelines/<name>)")
    parser.add_argument("--seeds", help="comma-separated seeds replacing the file's top-level seeds, "
                        "e.g. 0 (a stage's own seeds stay)")
    add_cluster_args(parser, "training tasks and evaluation actors")
    parser.add_argument("--dry-run", action="store_true", help="print the stages and exit")
    parser.add_argument("--publish", metavar="FILE", help="after a successful run, write its scorecard "
                        "(with the command, commit, date and the stages' wall time) to FILE")
    args = parser.parse_args(argv)
    try:
        spec = load_pipeline(args.pipeline)
        if args.seeds:
            spec = dataclasses.replace(spec, seeds=parse_seeds(args.seeds))
        for name in args.force:
            spec.stage(name)
        out = Path(args.out) if args.out else default_out_dir(spec)
        runner = PipelineRunner(spec, out, args.overrides, args.tracking_uri, args.ray_address)
        if args.dry_run:
            for stage in spec.stages:
                prev = runner.recorded(stage.name)
                fp = runner.fingerprint(stage)
                state = "unchanged" if prev and prev.fingerprint == fp else "to run"
                deps = ", ".join(stage.depends_on()) or "-"
                print(f"  {stage.name:<16} {stage.kind:<9} needs {deps:<30} {state} ({fp})")
            return 0
        rc = runner.run(only=args.only, force=tuple(args.force))
        if rc == 0 and args.publish:
            publish_scorecard(runner, args.publish)
        return rc
    except (ConfigError, TrackingUnavailable) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
