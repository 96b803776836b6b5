"""Send a run's buffered tracking to MLflow: `python -m platform.replay <run dir> [...]`.

For runs whose tracking server was unreachable when they ended: their metrics (with the
original steps and timestamps), the checkpoint artifacts and the final status wait in
`<run dir>/tracking/<run id>/` (platform/tracking_buffer.py). This sends what is still owed
to the server the run was logging to, or with `--tracking-uri` to another one (as a new run
carrying the run's config). Every journal below the directory is replayed, so a sweep
directory replays all its trials. Sending twice is harmless: nothing is sent twice.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from platform.tracking import TrackingUnavailable


def main(argv: list[str] | None = None) -> int:
    """CLI entry point."""
    parser = argparse.ArgumentParser(prog="python -m platform.replay", description=__doc__)
    parser.add_argument("run_dirs", nargs="+", type=Path, help="run (or sweep) directories")
    parser.add_argument("--tracking-uri", help="send to this server instead of the run's own")
    args = parser.parse_args(argv)
    from platform.tracking_buffer import replay_run_dir

    failed = 0
    for run_dir in args.run_dirs:
        try:
            failed += sum(bool(r["error"]) for r in replay_run_dir(run_dir, args.tracking_uri))
        except (FileNotFoundError, TrackingUnavailable, RuntimeError) as err:
            print(f"error: {err}", file=sys.stderr)
            failed += 1
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
