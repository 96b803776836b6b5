"""Schedule a pipeline with cron: `python -m platform.pipeline schedule pipelines/<x>.yaml --at 02:00`.

Installs one line in the user's crontab (kept beside any other entries), tagged with a marker
comment so that `--list` finds it and `--remove` deletes exactly it. The line runs the pipeline
from the checkout with this interpreter, under `flock` so that a night that overruns is not
started twice, and appends its output to a log under `runs/pipelines/`. `--systemd DIR` writes
an equivalent systemd service + timer pair instead (install them with systemctl; see README).
"""

from __future__ import annotations

import argparse
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

from platform.config import ConfigError
from platform.paths import PROJECT_ROOT, resolve_path
from platform.pipeline.spec import load_pipeline

MARKER = "# mdt-pipeline:"


def parse_at(at: str) -> tuple[int, int]:
    """`"02:00"` -> (2, 0); ConfigError on anything else."""
    match = re.fullmatch(r"(\d{1,2}):(\d{2})", at.strip())
    if not match or int(match[1]) > 23 or int(match[2]) > 59:
        raise ConfigError(f"--at {at!r}: expected HH:MM (24 h), e.g. 02:00")
    return int(match[1]), int(match[2])


def _pipeline_name(path: Path) -> str:
    return load_pipeline(path).name


def command_line(path: Path, extra: list[str]) -> str:
    """The shell command a scheduler runs: cd to the checkout, run the pipeline, log."""
    name = _pipeline_name(path)
    log = PROJECT_ROOT / "runs" / "pipelines" / f"{name}.log"
    lock = PROJECT_ROOT / "runs" / "pipelines" / f".{name}.lock"
    run = [sys.executable, "-m", "platform.pipeline", str(path)] + extra
    prefix = f"flock -n {shlex.quote(str(lock))} " if shutil.which("flock") else ""
    return (f"cd {shlex.quote(str(PROJECT_ROOT))} && mkdir -p {shlex.quote(str(log.parent))} && "
            f"{prefix}{shlex.join(run)} >> {shlex.quote(str(log))} 2>&1")


def cron_line(path: Path, at: str, extra: list[str]) -> str:
    """One crontab line running the pipeline daily at `at`, with its marker."""
    hour, minute = parse_at(at)
    return f"{minute} {hour} * * * {command_line(path, extra)} {MARKER}{_pipeline_name(path)}"


def _crontab() -> str:
    exe = shutil.which("crontab")
    if exe is None:
        raise ConfigError("crontab is not installed (Debian/Ubuntu: apt-get install cron)")
    return exe


def read_crontab() -> str:
    """The current user's crontab ('' when there is none)."""
    out = subprocess.run([_crontab(), "-l"], capture_output=True, text=True)
    if out.returncode != 0:
        if "no crontab" in out.stderr.lower():
            return ""
        raise RuntimeError(f"crontab -l failed: {out.stderr.strip()}")
    return out.stdout


def write_crontab(text: str) -> None:
    """Replace the current user's crontab with `text`."""
    out = subprocess.run([_crontab(), "-"], input=text, capture_output=True, text=True)
    if out.returncode != 0:
        raise RuntimeError(f"crontab - failed: {out.stderr.strip()}")


def entries() -> dict[str, str]:
    """Installed pipeline entries: name -> crontab line."""
    found = {}
    for line in read_crontab().splitlines():
        if MARKER in line:
            found[line.rsplit(MARKER, 1)[1].strip()] = line
    return found


def install(path: Path, at: str, extra: list[str]) -> str:
    """Add (or replace) the cron entry of this pipeline; return the line."""
    line = cron_line(path, at, extra)
    name = _pipeline_name(path)
    kept = [raw for raw in read_crontab().splitlines() if not raw.endswith(f"{MARKER}{name}")]
    write_crontab("\n".join(kept + [line]) + "\n")
    return line


def remove(name: str) -> bool:
    """Remove the entry of pipeline `name` (or of a pipeline file); False if there was none."""
    if name.endswith((".yaml", ".yml")):
        name = _pipeline_name(resolve_path(name))
    lines = read_crontab().splitlines()
    kept = [raw for raw in lines if not raw.endswith(f"{MARKER}{name}")]
    if len(kept) == len(lines):
        return False
    write_crontab("\n".join(kept) + ("\n" if kept else ""))
    return True


def systemd_units(path: Path, at: str, extra: list[str]) -> dict[str, str]:
    """A oneshot service and a daily timer equivalent to the cron entry: filename -> text."""
    hour, minute = parse_at(at)
    name = _pipeline_name(path)
    unit = f"mdt-pipeline-{name}"
    service = (f"[Unit]\nDescription=MDT pipeline {name}\n\n[Service]\nType=oneshot\n"
               f"WorkingDirectory={PROJECT_ROOT}\nExecStart=/bin/sh -c {shlex.quote(command_line(path, extra))}\n")
    timer = (f"[Unit]\nDescription=Run MDT pipeline {name} daily at {at}\n\n[Timer]\n"
             f"OnCalendar=*-*-* {hour:02d}:{minute:02d}:00\nPersistent=true\nUnit={unit}.service\n\n"
             f"[Install]\nWantedBy=timers.target\n")
    return {f"{unit}.service": service, f"{unit}.timer": timer}


def main(argv: list[str] | None = None) -> int:
    """CLI: install, list or remove scheduled pipeline runs."""
    parser = argparse.ArgumentParser(prog="python -m platform.pipeline schedule", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("pipeline", nargs="?", help="pipelines/<x>.yaml")
    parser.add_argument("--at", help="daily time HH:MM (the machine's local time)")
    parser.add_argument("--list", action="store_true", help="list installed pipeline entries")
    parser.add_argument("--remove", metavar="NAME_OR_FILE", help="remove a pipeline's entry")
    parser.add_argument("--tracking-uri", help="passed to the scheduled run")
    parser.add_argument("--ray-address", help="passed to the scheduled run")
    parser.add_argument("--systemd", metavar="DIR", help="write a systemd service + timer to DIR instead")
    args = parser.parse_args(argv)
    try:
        if args.list:
            for name, line in entries().items():
                print(f"{name}: {line}")
            return 0
        if args.remove:
            ok = remove(args.remove)
            print(f"removed {args.remove}" if ok else f"no scheduled entry for {args.remove}")
            return 0 if ok else 1
        if not args.pipeline or not args.at:
            parser.error("give a pipeline file and --at HH:MM (or --list / --remove)")
        path = resolve_path(args.pipeline)
        extra = []
        if args.tracking_uri:
            extra += ["--tracking-uri", args.tracking_uri]
        if args.ray_address:
            extra += ["--ray-address", args.ray_address]
        if args.systemd:
            out = Path(args.systemd)
            out.mkdir(parents=True, exist_ok=True)
            for fname, text in systemd_units(path, args.at, extra).items():
                (out / fname).write_text(text)
                print(f"wrote {out / fname}")
            return 0
        print(install(path, args.at, extra))
        return 0
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
