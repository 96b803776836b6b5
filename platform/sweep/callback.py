"""Driver-side MLflow logging of a sweep: one child run per Tune trial, written from one process.

A trial's child run logs the trial's plan (the YAML it trains) as params and `config.yaml`,
the swept params as `sweep.<key>`, its metric history, and at the end its artifacts and
checkpoint. The trial -> run id map is kept in `mlflow_runs.json` (written atomically), so a
resumed sweep reuses the runs of its trials.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from platform.files import atomic_write_text
from platform.sweep.trials import read_plan


def trial_tracker(tracker: Any, parent_id: str, sweep_dir: Path) -> Any:
    """A `ray.tune.Callback` that mirrors the sweep's trials as MLflow child runs."""
    from ray import tune

    from platform.tracking import log_checkpoint, log_run_record

    runs_file = sweep_dir / "mlflow_runs.json"

    class TrialTracker(tune.Callback):
        """See the module docstring."""

        def __init__(self) -> None:
            self.runs: dict[str, str] = json.loads(runs_file.read_text()) if runs_file.is_file() else {}

        def on_trial_start(self, iteration, trials, trial, **info) -> None:
            key = trial.config["trial"]["key"]
            if key in self.runs and tracker.run_exists(self.runs[key]):
                return
            plan = read_plan(sweep_dir, trial.config["trial"]["runs"][0])
            run_id = tracker.start_run(key, parent_run_id=parent_id, tags={"kind": "trial"})
            log_run_record(tracker, run_id, plan.config_yaml)
            tracker.log_params(run_id, {f"sweep.{k}": v for k, v in plan.params.items()})
            self.runs[key] = run_id
            atomic_write_text(runs_file, json.dumps(self.runs, indent=1))

        def on_trial_result(self, iteration, trials, trial, result, **info) -> None:
            run_id = self.runs.get(trial.config["trial"]["key"])
            if run_id:
                metrics = {k: v for k, v in result.items() if k.startswith(("train/", "eval/"))}
                tracker.log_metrics(run_id, metrics, int(result.get("step", iteration)))

        def on_trial_complete(self, iteration, trials, trial, **info) -> None:
            run_id = self.runs.get(trial.config["trial"]["key"])
            result = trial.last_result or {}
            if not run_id:
                return
            run_dir = Path(result.get("run_dir", ""))
            for name in ("config.yaml", "eval.json", "result.json"):
                if (run_dir / name).is_file():
                    tracker.log_artifact(run_id, run_dir / name)
            if result.get("checkpoint") and Path(result["checkpoint"]).is_dir():
                log_checkpoint(tracker, run_id, result["checkpoint"])
            tracker.end_run(run_id, "FINISHED")

        def on_trial_error(self, iteration, trials, trial, **info) -> None:
            run_id = self.runs.get(trial.config["trial"]["key"])
            if run_id:
                tracker.end_run(run_id, "FAILED")

    return TrialTracker()
