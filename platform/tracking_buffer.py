"""Tracking that cannot take training down: a run's metrics go to disk first, MLflow second.

A killed tracking server used to block a training step for minutes, then raise out of the
Lightning callback and lose the run. Now `RunTracking.log_metrics` only appends one line to
the run's journal, `<run dir>/tracking/<run id>/metrics.jsonl` (the bounded local buffer: the
writer never holds more than one MLflow batch in memory), and a background thread sends
complete lines to the server in order. While the server is down the thread retries every
`tracking.retry_s` and training goes on; when it is back, the buffered metrics go out with
their original steps and timestamps (a batch whose reply was lost and is sent again is
deduplicated by MLflow, whose metric key includes the timestamp), so the server ends up with
every step exactly once. `state.json` beside the journal records how many bytes the server
has acknowledged and what is still owed: artifacts (the checkpoint) and the final status.

At the end of a run, `finish` waits up to `tracking.flush_timeout_s` for the server; if it
never comes back, the run still ends normally with its checkpoint and journal on disk, and
`python -m platform.replay <run dir>` (`replay_run_dir`) sends the rest later.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from platform.files import atomic_write_text
from platform.tracking import CHECKPOINT_FILES, Tracker, numeric

JOURNAL = "metrics.jsonl"
STATE = "state.json"
BATCH = 1000  # MLflow's limit of metrics per log_batch request


def tracking_dir(run_dir: Path, run_id: str) -> Path:
    """Where one MLflow run's journal and state live inside its run directory."""
    return Path(run_dir) / "tracking" / run_id


def _short(err: BaseException) -> str:
    text = str(err).strip().splitlines()
    return f"{type(err).__name__}: {text[0][:200]}" if text else type(err).__name__


class RunTracking:
    """The metrics journal and background writer of one MLflow run (module docstring)."""

    def __init__(self, tracker: Tracker, run_id: str, run_dir: Path, retry_s: float = 2.0,
                 flush_timeout_s: float = 60.0, run_name: str = "", tags: dict | None = None,
                 log: Callable[[str], None] | None = None, offline: bool = False) -> None:
        """Open (or continue, on resume) the run's journal and start the writer thread.

        `offline`: the run could not be created (the server was down); `run_id` is a local
        name, nothing is sent, and `replay_run_dir` creates the run (with `run_name`, `tags`).
        """
        self.tracker, self.run_id = tracker, run_id
        self.dir = tracking_dir(run_dir, run_id)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.retry_s, self.flush_timeout_s = retry_s, flush_timeout_s
        self.log = log or (lambda msg: print(msg, flush=True))
        self._lock = threading.Lock()
        self.state = read_state(self.dir) or {
            "uri": tracker.uri, "experiment": tracker.experiment, "run_id": run_id,
            "run_name": run_name, "tags": dict(tags or {}), "run_dir": str(run_dir),
            "sent_bytes": 0, "inputs": [], "artifacts": [], "status": None}
        self._save()
        self.journal_path = self.dir / JOURNAL
        self._journal = MetricsJournal(self.journal_path)
        self._wake, self._closing = threading.Event(), threading.Event()
        self._deadline = float("inf")
        self.down_since: float | None = None
        self.last_error = ""
        self._thread = threading.Thread(target=self._run, name=f"mlflow-writer-{run_id[:8]}", daemon=True)
        self.offline = offline
        if offline:
            self.down_since, self.last_error = time.monotonic(), "the run was never created"
        else:
            self._thread.start()

    # -- the training side: never touches the network -----------------------------------------
    def log_metrics(self, metrics: dict[str, Any], step: int) -> None:
        """Append `metrics` at `step` to the journal (NaN and inf kept) and wake the writer."""
        if self._journal.append(metrics, step):
            self._wake.set()

    def log_artifact(self, path: str | Path, artifact_path: str | None = None) -> None:
        """Owe an upload of `path`; it is sent by `finish` (or `replay_run_dir`)."""
        with self._lock:
            self.state["artifacts"].append([str(Path(path).resolve()), artifact_path])
            self._save()

    def log_dataset_file(self, run_dir: str | Path) -> None:
        """Owe the run's dataset input, from the `dataset.json` its training wrote (if any);
        sent by `finish` (or `replay_run_dir`), so an outage at the end of a run loses nothing."""
        from platform.dashboard import DATASET_FILE

        path = Path(run_dir) / DATASET_FILE
        if path.is_file():
            with self._lock:
                self.state.setdefault("inputs", []).append(json.loads(path.read_text()))
                self._save()

    def log_checkpoint(self, ckpt_dir: str | Path) -> None:
        """Owe the checkpoint files `load_policy` needs, under `checkpoint/`."""
        for name in CHECKPOINT_FILES:
            if (Path(ckpt_dir) / name).is_file():
                self.log_artifact(Path(ckpt_dir) / name, "checkpoint")

    def finish(self, status: str | None = "FINISHED", timeout_s: float | None = None) -> bool:
        """Send what is left (waiting at most `timeout_s`, default flush_timeout_s, for the
        server), then the owed artifacts and `status` (None: leave the run open); True when
        nothing is left owed."""
        timeout_s = self.flush_timeout_s if timeout_s is None else timeout_s
        self._deadline = time.monotonic() + timeout_s
        self._closing.set()
        self._wake.set()
        if self._thread.is_alive():
            # a call in flight is bounded by MLflow's HTTP knobs; do not wait past them for it
            self._thread.join(timeout_s + 60.0)
        self._journal.close()
        with self._lock:
            if status:
                self.state["status"] = self.state["final_status"] = status
            self._save()
        synced = self.pending_bytes() == 0 and self.down_since is None
        if synced:
            self.last_error = _send_owed(self.tracker, self.state, self._lock, self._save)
            synced = not self.last_error
        if not synced:
            self.log(f"[tracking] {self.tracker.uri} did not take everything ({self.last_error or 'unreachable'}); "
                     f"{self.pending_bytes()} bytes of metrics, {len(self.state['artifacts'])} artifacts, "
                     f"{len(self.state.get('inputs', []))} dataset inputs and "
                     f"the run's status stay in {self.dir}; send them later with: "
                     f"python -m platform.replay {self.state['run_dir']}")
        return synced

    def pending_bytes(self) -> int:
        """Journal bytes the server has not acknowledged."""
        size = self.journal_path.stat().st_size if self.journal_path.is_file() else 0
        return size - int(self.state["sent_bytes"])

    # -- the writer thread ----------------------------------------------------------------------
    def _run(self) -> None:
        while True:
            try:
                sent = _send_journal(self.tracker, self.state["run_id"], self.journal_path,
                                     self.state, self._lock, self._save)
                if self.down_since is not None:
                    self.log(f"[tracking] {self.tracker.uri} is back after "
                             f"{time.monotonic() - self.down_since:.0f} s; sent the buffered metrics "
                             f"({sent} records)")
                    self.down_since = None
            except Exception as err:  # any failure of the server or the network: retry later
                self.last_error = _short(err)
                if self.down_since is None:
                    self.down_since = time.monotonic()
                    self.log(f"[tracking] {self.tracker.uri} unreachable ({self.last_error}); training "
                             f"goes on, metrics wait in {self.journal_path} (retrying every {self.retry_s:g} s)")
                if self._closing.is_set() and time.monotonic() >= self._deadline:
                    return
                self._wake.wait(self.retry_s)
                self._wake.clear()
                continue
            if self._closing.is_set() and self.pending_bytes() == 0:
                return
            self._wake.wait(1.0)
            self._wake.clear()

    def _save(self) -> None:
        atomic_write_text(self.dir / STATE, json.dumps(self.state, indent=1))


class MetricsJournal:
    """A run's metrics, one JSON line per step (`{"step", "ts", "metrics"}`), each (metric,
    step) once: a run resumed from a checkpoint older than its last logged step recomputes
    those steps, and the journal already holds them, so the server gets each step once."""

    def __init__(self, path: Path) -> None:
        """Open (or continue) the journal at `path`."""
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        _drop_partial_line(self.path)  # a line cut by a killed process was never complete
        self._logged = _logged_pairs(self.path)
        self._file = open(self.path, "ab")

    def append(self, metrics: dict[str, Any], step: int) -> bool:
        """Append what is new at `step` (NaN and inf kept); whether anything was."""
        fresh = {k: v for k, v in numeric(metrics).items() if (k, int(step)) not in self._logged}
        if not fresh:
            return False
        self._logged.update((k, int(step)) for k in fresh)
        record = {"step": int(step), "ts": int(time.time() * 1000), "metrics": fresh}
        self._file.write((json.dumps(record) + "\n").encode())
        self._file.flush()  # in the OS's hands now: it survives a killed process
        return True

    def close(self) -> None:
        """Close the file."""
        self._file.close()


def read_state(folder: Path) -> dict | None:
    """A run's tracking state.json, or None."""
    path = Path(folder) / STATE
    return json.loads(path.read_text()) if path.is_file() else None


def _logged_pairs(path: Path) -> set[tuple[str, int]]:
    """(metric, step) pairs a journal holds."""
    pairs: set[tuple[str, int]] = set()
    if path.is_file():
        for line in path.read_bytes().splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            pairs.update((k, int(rec["step"])) for k in rec["metrics"])
    return pairs


def _drop_partial_line(path: Path) -> None:
    if not path.is_file() or path.stat().st_size == 0:
        return
    data = path.read_bytes()
    if not data.endswith(b"\n"):
        with open(path, "r+b") as f:
            f.truncate(data.rfind(b"\n") + 1)


def _send_journal(tracker: Tracker, run_id: str, journal: Path, state: dict, lock: threading.Lock,
                  save: Callable[[], None]) -> int:
    """Send the journal's complete lines after `state["sent_bytes"]`, a batch at a time,
    advancing the acknowledged offset after each; returns the records sent."""
    from mlflow.entities import Metric

    if not journal.is_file():
        return 0
    sent = 0
    with open(journal, "rb") as f:
        f.seek(int(state["sent_bytes"]))
        while True:
            items, end, n = [], f.tell(), 0
            while len(items) < BATCH:
                line = f.readline()
                if not line.endswith(b"\n"):  # end of file, or a line still being written
                    break
                end += len(line)
                n += 1
                try:
                    rec = json.loads(line)
                except json.JSONDecodeError:
                    continue  # a damaged line cannot be sent; the ones after it can
                items += [Metric(k, float(v), int(rec["ts"]), int(rec["step"]))
                          for k, v in rec["metrics"].items()]
            if n == 0:
                return sent
            if items:
                tracker.client.log_batch(run_id, metrics=items)
            with lock:
                state["sent_bytes"] = end
                save()
            sent += n
            f.seek(end)


def _send_owed(tracker: Tracker, state: dict, lock: threading.Lock, save: Callable[[], None]) -> str:
    """Upload the owed dataset inputs and artifacts, then the owed status; '' when done, else
    the error (and what failed stays owed)."""
    from platform.dashboard import send_dataset

    try:
        while state.get("inputs"):  # a state.json of an earlier version owes none
            send_dataset(tracker, state["run_id"], state["inputs"][0])
            with lock:
                state["inputs"].pop(0)
                save()
        while state["artifacts"]:
            path, artifact_path = state["artifacts"][0]
            if Path(path).exists():  # a checkpoint pruned since is no longer owed
                tracker.log_artifact(state["run_id"], path, artifact_path)
            with lock:
                state["artifacts"].pop(0)
                save()
        if state["status"]:
            tracker.end_run(state["run_id"], state["status"])
            with lock:
                state["status"], state["ended"] = None, True
                save()
    except Exception as err:  # the server went again: keep it owed
        return _short(err)
    return ""


def replay_run_dir(run_dir: Path, uri: str | None = None, log: Callable[[str], None] | None = None) -> list[dict]:
    """Send what every run journal below `run_dir` still owes (metrics, artifacts, status) to
    its server, or to `uri` (then as a new run there); returns one summary dict per run."""
    from platform.locks import live_holder
    from platform.tracking import log_run_record

    log = log or (lambda msg: print(msg, flush=True))
    run_dir = Path(run_dir)
    folders = sorted(p.parent for p in run_dir.rglob(f"tracking/*/{STATE}"))
    if not folders:
        raise FileNotFoundError(f"{run_dir}: no run journals here (expected tracking/<run id>/{STATE})")
    out = []
    for folder in folders:
        owner = folder.parent.parent
        busy = live_holder(owner)
        if busy:
            raise RuntimeError(f"{owner} is still in use by process {busy.get('pid')} "
                               f"({busy.get('cmd', '?')}); replay after it has finished")
        state, lock = read_state(folder), threading.Lock()

        def save(folder: Path = folder, state: dict = state) -> None:
            atomic_write_text(folder / STATE, json.dumps(state, indent=1))

        target = uri or state["uri"]
        tracker = Tracker(target, state["experiment"])
        if target != state["uri"] or not tracker.run_exists(state["run_id"]):
            old = state["run_id"]
            state["run_id"] = tracker.start_run(state.get("run_name") or old,
                                                tags={**state.get("tags", {}), "replayed_from": old})
            config = owner / "config.yaml"
            if config.is_file():
                log_run_record(tracker, state["run_id"], config.read_text())
            state.update(uri=target, sent_bytes=0, status=state.get("final_status"))
            save()
            log(f"[replay] {folder}: run {old} is not on {target}; created run {state['run_id']}")
        records = _send_journal(tracker, state["run_id"], folder / JOURNAL, state, lock, save)
        error = _send_owed(tracker, state, lock, save)
        out.append({"folder": str(folder), "run_id": state["run_id"], "uri": target,
                    "records": records, "error": error})
        log(f"[replay] {folder}: sent {records} metric records to run {state['run_id']} ({target})"
            + (f"; still owed: {error}" if error else "; nothing left owed"))
    return out
