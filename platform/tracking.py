"""MLflow tracking: runs, nested runs, params, metrics and artifacts.

All writes go through one `Tracker` per process with explicit run ids (no global active run),
so a sweep driver can keep a parent run and one child run per trial open at once.

A tracking server is checked before anything starts (`check_reachable`: one HTTP request with
`tracking.connect_timeout_s`), and MLflow's own HTTP retry and timeout knobs are set from the
config, since their defaults make one failed call block for about four minutes. During a
run, metrics go through `platform.tracking_buffer.RunTracking`, so an outage never blocks
training.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

from platform.files import atomic_write_text
from platform.paths import PROJECT_ROOT

PARENT_TAG = "mlflow.parentRunId"
EXPERIMENT_KIND_TAG = "mlflow.experimentKind"
# MLflow 3's UI opens a custom-model experiment on its runs table (a GenAI one on traces)
MODEL_TRAINING = "custom_model_development"


class TrackingUnavailable(RuntimeError):
    """The tracking server does not answer (the message names the URI and the way out)."""


# run_exists retries a failed lookup after each of these waits: about 3.5 s in all, which rides
# out a server restart or a proxy's brief 503s; one failed lookup must never start a new run
RUN_CHECK_BACKOFF_S = (0.5, 1.0, 2.0)


def run_missing(err: BaseException) -> bool:
    """Whether `err` is the store saying "this run does not exist" (MLflow's
    RESOURCE_DOES_NOT_EXIST, sent with HTTP 404), not a failure to answer."""
    return getattr(err, "error_code", None) == "RESOURCE_DOES_NOT_EXIST"


def local_store_uri() -> str:
    """The default store: SQLite in the repository (what an empty `tracking.uri` means)."""
    return f"sqlite:///{PROJECT_ROOT / 'mlflow.db'}"


def local_artifact_location(uri: str) -> str | None:
    """Where a new experiment of the store `uri` keeps its artifacts: `mlartifacts/` beside a
    SQLite file (for the default store, the repository's), else None: MLflow's own default,
    inside a file store, or wherever a server puts them."""
    if not uri.startswith("sqlite:///"):
        return None
    db = Path(uri.removeprefix("sqlite:///").split("?", 1)[0])
    return (db.resolve().parent / "mlartifacts").as_uri()


def check_reachable(uri: str, timeout_s: float = 5.0) -> None:
    """Raise TrackingUnavailable unless an http(s) tracking server answers within `timeout_s`
    (any HTTP answer counts; other stores are local files and need no check)."""
    import urllib.error
    import urllib.request

    if not uri.startswith(("http://", "https://")):
        return
    try:
        urllib.request.urlopen(uri.rstrip("/") + "/health", timeout=timeout_s).close()
    except urllib.error.HTTPError:
        return  # it answered (a server without /health, or behind a proxy)
    except (urllib.error.URLError, OSError, ValueError) as err:
        reason = getattr(err, "reason", err)
        raise TrackingUnavailable(
            f"MLflow tracking server {uri} is not reachable ({reason}; waited at most "
            f"{timeout_s:g} s); start it, or track to the local store instead: leave "
            f"tracking.uri empty (drop --tracking-uri) to use {local_store_uri()}") from None


def set_http_knobs(timeout_s: int = 10, max_retries: int = 2, backoff_factor: int = 1) -> None:
    """MLflow's REST client settings, explicitly (its defaults: 120 s, 7 retries, factor 2)."""
    os.environ["MLFLOW_HTTP_REQUEST_TIMEOUT"] = str(int(timeout_s))
    os.environ["MLFLOW_HTTP_REQUEST_MAX_RETRIES"] = str(int(max_retries))
    os.environ["MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR"] = str(int(backoff_factor))


class Tracker:
    """A thin MLflow client bound to one tracking URI and experiment."""

    def __init__(self, uri: str, experiment: str, connect_timeout_s: float = 5.0,
                 http: dict[str, int] | None = None) -> None:
        """Check the server (TrackingUnavailable), set the HTTP knobs (`set_http_knobs`
        keywords) and find or create the experiment."""
        check_reachable(uri, connect_timeout_s)
        set_http_knobs(**(http or {}))
        import mlflow
        from mlflow.tracking import MlflowClient

        os.environ.setdefault("MLFLOW_ENABLE_ASYNC_LOGGING", "false")
        mlflow.set_tracking_uri(uri)
        self.experiment = experiment
        self.uri = uri
        self.client = MlflowClient(tracking_uri=uri)
        found = self.client.get_experiment_by_name(experiment)
        if found is None:
            # beside the store, not where the process runs: a store in a temp dir (a test)
            # or on a shared disk (a Ray cluster, whose workers run in a copy of the checkout)
            # keeps its artifacts with it
            location = local_artifact_location(uri)
            try:
                self.experiment_id = self.client.create_experiment(
                    experiment, artifact_location=location, tags={EXPERIMENT_KIND_TAG: MODEL_TRAINING}
                )
            except Exception:  # created concurrently by another process
                self.experiment_id = self.client.get_experiment_by_name(experiment).experiment_id
        else:
            self.experiment_id = found.experiment_id
            if EXPERIMENT_KIND_TAG not in (found.tags or {}):  # made by an earlier version
                self.client.set_experiment_tag(self.experiment_id, EXPERIMENT_KIND_TAG, MODEL_TRAINING)

    def start_run(
        self, name: str, parent_run_id: str | None = None, tags: dict[str, str] | None = None
    ) -> str:
        """Create a run (nested under `parent_run_id` if given) and return its id."""
        all_tags = dict(tags or {})
        if parent_run_id:
            all_tags[PARENT_TAG] = parent_run_id
        run = self.client.create_run(self.experiment_id, run_name=name, tags=all_tags)
        return run.info.run_id

    def run_exists(self, run_id: str, retry_s: tuple[float, ...] = RUN_CHECK_BACKOFF_S) -> bool:
        """Whether `run_id` is a run in this store: False only when the store says it does not
        exist; any other error (a 503, a timeout) is retried after each of `retry_s`, then
        TrackingUnavailable naming the server and the run."""
        for attempt, delay in enumerate((*retry_s, None)):
            try:
                self.client.get_run(run_id)
                return True
            except Exception as err:  # noqa: BLE001 - sorted below; only "missing" answers False
                if run_missing(err):
                    return False
                if delay is None:
                    first = (str(err).strip().splitlines() or [type(err).__name__])[0][:300]
                    raise TrackingUnavailable(
                        f"MLflow tracking server {self.uri}: could not tell whether run {run_id} "
                        f"exists ({attempt + 1} tries over {sum(retry_s):g} s; last error "
                        f"{type(err).__name__}: {first}); a new run is only started for a run "
                        f"the server says does not exist. Retry when the server answers") from err
                time.sleep(delay)
        raise AssertionError("unreachable")

    def log_params(self, run_id: str, params: dict[str, Any]) -> None:
        """Log a flat dict of params (values stringified; MLflow batches of 100)."""
        from mlflow.entities import Param

        existing = self.client.get_run(run_id).data.params
        items = [
            Param(k, str(v)[:6000]) for k, v in params.items() if k not in existing
        ]
        for i in range(0, len(items), 100):
            self.client.log_batch(run_id, params=items[i : i + 100])

    def log_metrics(self, run_id: str, metrics: dict[str, float], step: int | None = None,
                    timestamp_ms: int | None = None) -> None:
        """Log the numeric entries of `metrics` at `step`; NaN and infinities are logged as
        such (MLflow stores them), so a diverged run's curve shows where it diverged."""
        from mlflow.entities import Metric
        from mlflow.utils.time import get_current_time_millis

        now = get_current_time_millis() if timestamp_ms is None else int(timestamp_ms)
        items = [Metric(k, float(v), now, int(step or 0)) for k, v in numeric(metrics).items()]
        for i in range(0, len(items), 1000):
            self.client.log_batch(run_id, metrics=items[i : i + 1000])

    def log_artifact(self, run_id: str, path: str | Path, artifact_path: str | None = None) -> None:
        """Upload a file or a directory as an artifact."""
        path = Path(path)
        if path.is_dir():
            self.client.log_artifacts(run_id, str(path), artifact_path)
        else:
            self.client.log_artifact(run_id, str(path), artifact_path)

    def log_text(self, run_id: str, text: str, artifact_file: str) -> None:
        """Store a string as an artifact file."""
        self.client.log_text(run_id, text, artifact_file)

    def set_tags(self, run_id: str, tags: dict[str, str]) -> None:
        """Set several tags on a run."""
        for key, value in tags.items():
            self.client.set_tag(run_id, key, value)

    def end_run(self, run_id: str, status: str = "FINISHED") -> None:
        """Mark a run FINISHED, FAILED or KILLED."""
        self.client.set_terminated(run_id, status=status)


CHECKPOINT_FILES = ("policy.pt", "config.yaml", "stats.json")  # enough to act; no optimiser


def log_checkpoint(tracker: Tracker, run_id: str, ckpt_dir: str | Path) -> None:
    """Upload the parts of a checkpoint that `load_policy` needs, under `checkpoint/`."""
    for name in CHECKPOINT_FILES:
        if (Path(ckpt_dir) / name).is_file():
            tracker.log_artifact(run_id, Path(ckpt_dir) / name, "checkpoint")


def numeric(metrics: dict[str, Any]) -> dict[str, float]:
    """The entries of `metrics` that are numbers (bools and strings left out), as floats."""
    return {k: float(v) for k, v in metrics.items()
            if isinstance(v, int | float) and not isinstance(v, bool)}


def tracker_for(cfg) -> Tracker:
    """The tracker an ExperimentConfig asks for (its server checked, its HTTP knobs set)."""
    return tracker_from(cfg.tracking)


def tracker_from(t: Any) -> Tracker:
    """The tracker of a TrackingConfig section."""
    return Tracker(t.resolved_uri(), t.experiment, t.connect_timeout_s,
                   {"timeout_s": t.http_timeout_s, "max_retries": t.http_max_retries,
                    "backoff_factor": t.http_backoff_factor})


def log_run_record(tracker: Tracker, run_id: str, config_yaml: str) -> None:
    """The run record every run carries: the resolved config as params and as `config.yaml`,
    both from the same YAML text (the one the run trains with)."""
    import yaml

    from platform.config import flatten

    tracker.log_params(run_id, flatten(yaml.safe_load(config_yaml)))
    tracker.log_text(run_id, config_yaml, "config.yaml")


def resume_or_start_run(tracker: Tracker, id_file: Path, name: str, tags: dict[str, str] | None = None,
                        parent_run_id: str | None = None, resume: bool = True) -> tuple[str, bool]:
    """The run whose id `id_file` records, if `resume` and it still exists; else a new run whose
    id is written there (atomically). Returns (run id, whether it is new). Only a run the store
    says does not exist is replaced: a server that fails to answer is TrackingUnavailable
    (`Tracker.run_exists`), never a second run."""
    if resume and id_file.is_file():
        run_id = id_file.read_text().strip()
        if run_id and tracker.run_exists(run_id):
            return run_id, False
    run_id = tracker.start_run(name, parent_run_id=parent_run_id, tags=tags)
    atomic_write_text(id_file, run_id)
    return run_id, True
