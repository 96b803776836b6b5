"""Exclusive use of a run or sweep directory: one process at a time, its PID named to others.

Two trainings in one run directory used to overwrite each other's checkpoints and both report
success. `exclusive_dir` holds an `flock` on `<dir>/.lock` for as long as the work runs; the
kernel drops it when the holder dies, however it dies. The file also records who holds it
(PID, host, command) and whether the holder let go cleanly:

- a second process while the holder lives: `DirLockedError` at once, naming the holder's PID;
- after a holder that died without letting go (SIGKILL, power loss): only a resuming caller
  (`--resume`, a sweep trial, a pipeline stage) may continue; a fresh start is refused, since
  it would silently replace the interrupted run's checkpoints and tracking run;
- after a clean finish (or a Python exception): anyone.

Re-entrant within one process, so `train.main` and the `train()` it calls share one lock.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

LOCK_FILE = ".lock"
_HELD: dict[str, list] = {}  # resolved dir -> [open lock file, depth] held by this process


class DirLockedError(RuntimeError):
    """Another process holds the directory, or one died there and this caller does not resume."""


def _describe(record: dict) -> str:
    when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(record.get("since", 0)))
    return (f"{record.get('what', 'a process')} process {record.get('pid', '?')} on "
            f"{record.get('host', '?')} since {when} ({record.get('cmd', '?')})")


def _read(f) -> dict:
    f.seek(0)
    try:
        return json.loads(f.read() or "{}")
    except json.JSONDecodeError:
        return {}


def _write(f, record: dict) -> None:
    f.seek(0)
    f.truncate()
    f.write(json.dumps(record))
    f.flush()
    os.fsync(f.fileno())


def holder(path: str | Path) -> dict:
    """What `<path>/.lock` records (pid, host, what, cmd, since, state); {} if there is none."""
    try:
        with open(Path(path) / LOCK_FILE) as f:
            return _read(f)
    except FileNotFoundError:
        return {}


@contextmanager
def exclusive_dir(path: str | Path, what: str, resume: bool) -> Iterator[Path]:
    """Hold `path` (created if missing) for this process; see the module docstring."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    key = str(path.resolve())
    if key in _HELD:  # this process already holds it: nest
        _HELD[key][1] += 1
        try:
            yield path
        finally:
            _HELD[key][1] -= 1
        return
    f = open(path / LOCK_FILE, "a+")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        record = _read(f)
        f.close()
        raise DirLockedError(
            f"{path} is in use by {_describe(record)}; wait for it to finish, stop it, or give "
            "this run another directory (--run-dir, or another name/seed)") from None
    try:
        before = _read(f)
        if before.get("state") == "held" and not resume:
            raise DirLockedError(
                f"{path}: {_describe(before)} died here without finishing; continue it with "
                f"--resume, or delete {path / LOCK_FILE} to start this directory over")
        _write(f, {"pid": os.getpid(), "host": socket.gethostname(), "what": what,
                   "cmd": " ".join(sys.argv)[:300], "since": time.time(), "state": "held"})
    except BaseException:
        f.close()
        raise
    _HELD[key] = [f, 1]
    try:
        yield path
    finally:
        del _HELD[key]
        try:
            _write(f, {**_read(f), "state": "released", "until": time.time()})
        finally:
            f.close()  # closing drops the flock


def live_holder(path: str | Path) -> dict:
    """The record of a live process holding `path` (another process; not this one), else {}."""
    lock = Path(path) / LOCK_FILE
    if not lock.is_file() or str(Path(path).resolve()) in _HELD:
        return {}
    with open(lock, "a+") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return _read(f) or {"pid": "?"}
        fcntl.flock(f, fcntl.LOCK_UN)
    return {}
