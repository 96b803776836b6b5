"""Driver-side MLflow logging of a sweep: one child run per Tune trial, written from one process.

A trial's child run logs the trial's plan (the YAML it trains) as params and `config.yaml`,
the swept params as `sweep.<key>`, its metric history, and at the end its artifacts, checkpoint
and rollout videos (`videos/`). The trial -> run id map is kept in `mlflow_runs.json` (written
atomically), so a resumed sweep reuses the runs of its trials. Metrics, artifacts and the final
status go through a `RunTracking` journal per trial (`<sweep>/trials/<key>/tracking/`), so a
tracking server that goes down stops no trial and loses nothing: `python -m platform.replay
<sweep dir>` sends what it could not take (and creates the runs of trials that started while
it was down).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from platform.config import from_yaml
from platform.files import atomic_write_text
from platform.sweep.spec import setting_label
from platform.sweep.trials import RUN_ID_FILE, read_plan

# how long the end of one trial waits for an unreachable server (Tune's loop waits with it)
TRIAL_FLUSH_S = 10.0


def trial_tracker(tracker: Any, parent_id: str, sweep_dir: Path) -> Any:
    """A `ray.tune.Callback` that mirrors the sweep's trials as MLflow child runs."""
    from ray import tune

    from platform.tracking import PARENT_TAG, TrackingUnavailable, log_run_record

    runs_file = sweep_dir / "mlflow_runs.json"

    class TrialTracker(tune.Callback):
        """See the module docstring."""

        def __init__(self) -> None:
            self.runs: dict[str, str] = json.loads(runs_file.read_text()) if runs_file.is_file() else {}
            self.journals: dict[str, Any] = {}  # trial key -> RunTracking

        def on_trial_start(self, iteration, trials, trial, **info) -> None:
            from platform.tracking_buffer import RunTracking

            key = trial.config["trial"]["key"]
            plan = read_plan(sweep_dir, trial.config["trial"]["runs"][0])
            tc = from_yaml(plan.config_yaml, f"plans/{plan.key}.yaml").tracking
            label = setting_label(plan.params)
            seed = trial.config["trial"]["seed"]
            name = f"{label},seed={seed}" if seed >= 0 else f"{label},trial={trial.trial_id}"
            tags = {"kind": "trial", PARENT_TAG: parent_id, "sweep.setting": label, "sweep.key": key}
            offline, known = False, self.runs.get(key)
            try:
                exists = known is not None and tracker.run_exists(known)
            except TrackingUnavailable as err:
                # the server never said the run is gone: keep it (its journal sends later);
                # a new run here would split the trial's history in two
                print(f"[sweep] trial {key}: keeping MLflow run {known}; {err}", flush=True)
                exists = True
            try:
                if not exists:
                    run_id = tracker.start_run(name, parent_run_id=parent_id, tags={k: v for k, v in tags.items()
                                                                                   if k != PARENT_TAG})
                    log_run_record(tracker, run_id, plan.config_yaml)
                    tracker.log_params(run_id, {f"sweep.{k}": v for k, v in plan.params.items()})
                    self.runs[key] = run_id
                    atomic_write_text(runs_file, json.dumps(self.runs, indent=1))
            except Exception as err:  # the server is down: the trial runs, replay creates its run
                print(f"[sweep] trial {key}: MLflow run not created ({type(err).__name__}); "
                      f"its metrics are kept for python -m platform.replay {sweep_dir}", flush=True)
                self.runs.pop(key, None)
                offline = True
            run_id = self.runs.get(key, f"offline-{key}")
            for run in trial.config["trial"]["runs"]:  # the trainable logs system metrics into it
                id_file = sweep_dir / "trials" / run / RUN_ID_FILE
                if offline:
                    id_file.unlink(missing_ok=True)
                else:
                    atomic_write_text(id_file, run_id)
            self.journals[key] = RunTracking(tracker, run_id, sweep_dir / "trials" / key, tc.retry_s,
                                             TRIAL_FLUSH_S, name, tags, offline=offline)

        def on_trial_result(self, iteration, trials, trial, result, **info) -> None:
            journal = self.journals.get(trial.config["trial"]["key"])
            if journal is not None:
                metrics = {k: v for k, v in result.items() if k.startswith(("train/", "eval/"))}
                journal.log_metrics(metrics, int(result.get("step", iteration)))

        def on_trial_complete(self, iteration, trials, trial, **info) -> None:
            journal = self.journals.pop(trial.config["trial"]["key"], None)
            result = trial.last_result or {}
            if journal is None:
                return
            run_dir = Path(result.get("run_dir", ""))
            for name in ("config.yaml", "eval.json", "result.json"):
                if (run_dir / name).is_file():
                    journal.log_artifact(run_dir / name)
            if (run_dir / "videos").is_dir():  # the trial's rollout videos, under videos/
                journal.log_artifact(run_dir / "videos", "videos")
            journal.log_dataset_file(run_dir)  # owed like the artifacts: an outage loses nothing
            if result.get("checkpoint") and Path(result["checkpoint"]).is_dir():
                journal.log_checkpoint(result["checkpoint"])
            journal.finish("FINISHED")

        def on_trial_error(self, iteration, trials, trial, **info) -> None:
            journal = self.journals.pop(trial.config["trial"]["key"], None)
            if journal is not None:
                journal.finish("FAILED")

    return TrialTracker()
