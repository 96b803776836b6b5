"""What makes the MLflow UI read like a study, beside the experiment kind tag that every
`Tracker` sets: datasets as run inputs, system metrics, the results table of a parent run, a
shared UI view of a sweep's children grouped by setting, and the best checkpoint in the Model
Registry under the alias `champion`.

Everything here is best effort: a tracking server that does not take one of these calls is
reported and skipped, it never stops training (the metrics themselves go through the
buffered journal of platform/tracking_buffer.py).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from platform.tracking import CHECKPOINT_FILES, PARENT_TAG, Tracker

CHAMPION = "champion"
DATASET_FILE = "dataset.json"  # what train() writes beside config.yaml


def _best_effort(what: str, fn: Any, *args: Any, **kwargs: Any) -> Any:
    try:
        return fn(*args, **kwargs)
    except Exception as err:  # noqa: BLE001 - the dashboard never costs a run
        print(f"[mlflow] {what} skipped ({type(err).__name__}: {str(err)[:200]})", flush=True)
        return None


def describe_dataset(dataset: Any, name: str, source: str) -> dict:
    """What the runs table's Dataset column and the run page show of a training dataset."""
    # frame_ids is a numpy array in the built-in readers: len(), never its truth value
    n_frames = getattr(dataset, "num_frames", None)
    if n_frames is None:
        ids = getattr(dataset, "frame_ids", None)
        n_frames = len(ids) if ids is not None else 0
    n_frames = int(n_frames)  # a numpy integer would not go through json
    lang = int(getattr(dataset, "len_lang", 0))
    vis = int(getattr(dataset, "len_vis", 0))
    fingerprint = json.dumps({"name": name, "source": source, "frames": n_frames, "windows": vis,
                              "lang": lang}, sort_keys=True)
    return {"name": name, "source": source, "digest": hashlib.sha1(fingerprint.encode()).hexdigest()[:8],
            "frames": int(n_frames), "windows": vis, "language_annotations": lang,
            "label_fraction": round(lang / max(1, vis), 5)}


def send_dataset(tracker: Tracker, run_id: str, description: dict, context: str = "training") -> None:
    """Log a dataset description (describe_dataset) as an MLflow dataset input of the run;
    raises what the server raises (RunTracking keeps it owed, log_dataset skips it)."""
    from mlflow.entities import Dataset, DatasetInput, InputTag

    profile = {k: v for k, v in description.items() if k not in ("name", "digest", "source")}
    dataset = Dataset(name=description["name"], digest=description["digest"], source_type="local",
                      source=json.dumps({"uri": description["source"]}), profile=json.dumps(profile))
    tracker.client.log_inputs(run_id, datasets=[DatasetInput(dataset, [InputTag("mlflow.data.context", context)])])


def log_dataset(tracker: Tracker, run_id: str, description: dict, context: str = "training") -> None:
    """send_dataset, best effort (a server that does not take it is reported and skipped)."""
    _best_effort("dataset input", send_dataset, tracker, run_id, description, context)


def log_dataset_file(tracker: Tracker, run_id: str, run_dir: str | Path) -> None:
    """log_dataset from the `dataset.json` a training wrote into its run dir, if any."""
    path = Path(run_dir) / DATASET_FILE
    if path.is_file():
        log_dataset(tracker, run_id, json.loads(path.read_text()))


@contextlib.contextmanager
def system_metrics(tracking_uri: str, run_id: str | None, interval_s: float | None = None) -> Iterator[None]:
    """MLflow's own system-metrics logging (CPU, memory, GPU when present) into run `run_id`
    while the block runs; nothing when run_id is None. Its thread swallows logging errors.
    `interval_s` default: MLflow's MLFLOW_SYSTEM_METRICS_SAMPLING_INTERVAL, else 10 s."""
    if interval_s is None:
        interval_s = float(os.environ.get("MLFLOW_SYSTEM_METRICS_SAMPLING_INTERVAL") or 10.0)
    monitor = _best_effort("system metrics", _monitor, tracking_uri, run_id, interval_s) if run_id else None
    try:
        yield
    finally:
        if monitor is not None:
            _best_effort("system metrics", monitor.finish)


def _monitor(tracking_uri: str, run_id: str, interval_s: float) -> Any:
    from mlflow.system_metrics.system_metrics_monitor import SystemMetricsMonitor

    monitor = SystemMetricsMonitor(run_id, sampling_interval=interval_s, samples_before_logging=1,
                                   tracking_uri=tracking_uri)
    monitor.start()
    return monitor


def log_table(tracker: Tracker, run_id: str, columns: dict[str, list], artifact_file: str) -> None:
    """A results table as an MLflow table artifact (the UI renders it as a table)."""
    _best_effort("results table", tracker.client.log_table, run_id, data=columns, artifact_file=artifact_file)


SHARED_VIEW_TAG = "mlflow.sharedViewState."  # the UI's "share view": an experiment tag per view


def share_study_view(tracker: Tracker, key: str, parent_run_id: str, group_tag: str) -> str | None:
    """An MLflow UI view of a study's child runs grouped by tag `group_tag`, stored the way the
    UI's own "share view" stores one; returns its path (`#/experiments/<id>/runs?viewStateShareKey=<key>`).
    The UI keeps which parent rows are open in the browser only, so without this view a
    sweep's children stay folded under their parent."""
    state = {"searchFilter": f"tags.`{PARENT_TAG}` = '{parent_run_id}'",
             "groupBy": {"aggregateFunction": "average",
                         "groupByKeys": [{"mode": "tag", "groupByData": group_tag}]}}

    def share() -> bool:
        tracker.client.set_experiment_tag(tracker.experiment_id, SHARED_VIEW_TAG + key, json.dumps(state))
        return True

    if not _best_effort("shared view", share):
        return None
    return f"#/experiments/{tracker.experiment_id}/runs?viewStateShareKey={key}"


def register_champion(tracker: Tracker, name: str, run_id: str, checkpoint: str | Path,
                      tags: dict[str, str] | None = None, description: str = "") -> int | None:
    """Log `checkpoint`'s files (those load_policy needs) as run `run_id`'s `champion/`
    artifacts, register them as a new version of model `name` (with `tags`) and point the
    alias `champion` at it; returns the version (None if the store refused)."""
    tags = {k: str(v) for k, v in (tags or {}).items()}

    def register() -> int:
        client = tracker.client
        try:  # a resumed sweep or a rerun pipeline picks the same run again: keep its version
            current = client.get_model_version_by_alias(name, CHAMPION)
            if current.run_id == run_id and all(current.tags.get(k) == v for k, v in tags.items()):
                return int(current.version)
        except Exception:  # noqa: BLE001 - no such model or alias yet
            pass
        for fname in CHECKPOINT_FILES:
            if (Path(checkpoint) / fname).is_file():
                tracker.log_artifact(run_id, Path(checkpoint) / fname, CHAMPION)
        try:
            client.create_registered_model(name, description=description or None)
        except Exception:  # noqa: BLE001 - it exists already
            pass
        version = client.create_model_version(name, f"runs:/{run_id}/{CHAMPION}", run_id=run_id,
                                              tags=tags,
                                              description=description or None)
        client.set_registered_model_alias(name, CHAMPION, version.version)
        return int(version.version)

    version = _best_effort("model registry", register)
    if version is not None:
        print(f"[mlflow] registered {name} version {version} as models:/{name}@{CHAMPION}", flush=True)
    return version


def download_model(uri: str, tracking_uri: str, cache: str | Path) -> Path:
    """Fetch a registered checkpoint (`models:/<name>@<alias>`, `models:/<name>/<version>`)
    into `cache/<store digest>/<name>/v<version>-<run id>` (kept: a version never changes, an
    alias is resolved each time; the store's digest keeps two stores' version 1 apart, the run id
    a store recreated at the same URI, e.g. after deleting mlflow.db); returns the checkpoint
    directory that `load_policy` reads."""
    import shutil

    import mlflow
    from mlflow.tracking import MlflowClient

    ref = uri.removeprefix("models:/")
    name, alias = ref.split("@", 1) if "@" in ref else (ref.rsplit("/", 1)[0], None)
    client = MlflowClient(tracking_uri=tracking_uri, registry_uri=tracking_uri)
    try:
        version = (client.get_model_version_by_alias(name, alias) if alias is not None
                   else client.get_model_version(name, ref.rsplit("/", 1)[1]))
    except Exception as err:
        raise FileNotFoundError(f"{uri}: no such registered model version in {tracking_uri} "
                                f"({type(err).__name__}: {str(err)[:200]}); expected "
                                f"models:/<name>@{CHAMPION} or models:/<name>/<version>") from None
    store = hashlib.sha1(tracking_uri.encode()).hexdigest()[:8]
    dest = Path(cache) / store / name / f"v{version.version}-{(version.run_id or 'norun')[:12]}"
    if not (dest / "policy.pt").is_file():
        tmp = dest.with_name(dest.name + ".part")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        got = Path(mlflow.artifacts.download_artifacts(artifact_uri=f"models:/{name}/{version.version}",
                                                       dst_path=str(tmp), tracking_uri=tracking_uri,
                                                       registry_uri=tracking_uri))
        src = got if (got / "policy.pt").is_file() else got / CHAMPION
        shutil.rmtree(dest, ignore_errors=True)
        src.rename(dest)
        shutil.rmtree(tmp, ignore_errors=True)
    return dest
