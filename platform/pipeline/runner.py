"""The pipeline runner: runs (or resumes) the stages of one pipeline file in order.

Each stage has a fingerprint (platform/pipeline/fingerprint.py); a stage whose `stage.json`
records the same fingerprint and whose outputs exist is skipped; a stage interrupted half-way
resumes (a train stage continues from its last checkpoint, with `platform.train --resume`
semantics); `--only STAGE` retries one stage alone from its recorded inputs. Every invocation
is one MLflow parent run, each stage a nested run under it, each seed of a train stage a run
nested under its stage.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any

from platform import benchmarks
from platform.config import (
    ConfigError,
    ExperimentConfig,
    Layer,
    build_config,
    config_layers,
    from_resolved_dict,
    mapping_layers,
    nest,
    read_yaml,
)
from platform.files import atomic_write_text
from platform.paths import PROJECT_ROOT, resolve_path
from platform.pipeline.fingerprint import (
    code_version,
    config_digest,
    digest,
    flat_sets,
    without_tracking,
)
from platform.pipeline.spec import PipelineSpec, StageResult, StageSpec
from platform.pipeline.stages import EXECUTORS, outputs_exist
from platform.tracking import resume_or_start_run, tracker_from

STAGE_FILE = "stage.json"


class PipelineRunner:
    """Runs (or resumes) the stages of one pipeline file in order."""

    def __init__(self, spec: PipelineSpec, out_dir: Path, cli_sets: list[str],
                 tracking_uri: str | None = None, ray_address: str | None = None) -> None:
        from platform.config import TrackingConfig

        self.spec = spec
        self.out_dir = out_dir
        self.cli_sets = list(cli_sets)
        if tracking_uri:
            self.cli_sets.append(f"tracking.uri={tracking_uri}")
        self.ray_address = ray_address
        names = {f.name for f in dataclasses.fields(TrackingConfig)}
        tracking = dataclasses.replace(TrackingConfig(), **{
            k.split(".", 1)[1]: v for k, v in flat_sets(spec.overrides, self.cli_sets).items()
            if k.startswith("tracking.") and k.split(".", 1)[1] in names})
        self.tracker = tracker_from(tracking)  # the server checked first, MLflow's knobs set
        self.code = code_version() if "code" in spec.fingerprint else ""
        self.results: dict[str, StageResult] = {}
        self.run_id = ""
        self.forced: set[str] = set()

    # -- bookkeeping ----------------------------------------------------------------------------
    def stage_dir(self, name: str) -> Path:
        """Where a stage keeps its files."""
        return self.out_dir / name

    def recorded(self, name: str) -> StageResult | None:
        """The `stage.json` of a finished stage, if any."""
        path = self.stage_dir(name) / STAGE_FILE
        if not path.is_file():
            return None
        data = json.loads(path.read_text())
        return StageResult(data["fingerprint"], data["outputs"], data.get("run_id", ""),
                           data.get("seed_runs", {}), data.get("wall_s", 0.0))

    def _record(self, name: str, result: StageResult) -> None:
        atomic_write_text(self.stage_dir(name) / STAGE_FILE, json.dumps(
            {**dataclasses.asdict(result), "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S")}, indent=1))

    def input(self, ref: str, seed: int | None = None) -> Any:
        """The value of `stage.output` (per seed for a train stage's checkpoint)."""
        stage_name, _, output = ref.partition(".")
        res = self.results.get(stage_name) or self.recorded(stage_name)
        if res is None:
            raise ConfigError(f"{self.spec.source}: input {ref!r} is not available: stage "
                              f"'{stage_name}' has not finished (run it first, or without --only)")
        value = res.outputs.get(output or next(iter(res.outputs)))
        if isinstance(value, dict) and seed is not None and all(k.startswith("seed") for k in value):
            return value.get(f"seed{seed}", next(iter(value.values())))
        return value

    def _input_fingerprints(self, stage: StageSpec) -> dict[str, str]:
        # The run id too: a dependency that was rerun (e.g. --force) invalidates what uses it.
        fps = {}
        for dep in stage.depends_on():
            res = self.results.get(dep) or self.recorded(dep)
            fps[dep] = f"{res.fingerprint}:{res.run_id}" if res else "missing"
        return fps

    # -- configs --------------------------------------------------------------------------------
    def layers(self, stage: StageSpec, path: str | Path | None = None) -> list[Layer]:
        """The config file `path` (if any), then the layers every experiment stage shares: the
        pipeline's `set`, the stage's `set`, then `--set`."""
        return config_layers(path, self.cli_sets,
                             mapping_layers(f"{self.spec.source}: set", self.spec.overrides),
                             mapping_layers(f"{self.spec.source}: stage '{stage.name}' set",
                                            stage.params.get("set") or {}))

    def train_configs(self, stage: StageSpec) -> dict[int, ExperimentConfig]:
        """The resolved config of every seed of a train stage (inputs applied)."""
        seeds = stage.params.get("seeds") or list(self.spec.seeds)
        out = {}
        for seed in seeds:
            layers = self.layers(stage, stage.params["config"])
            for key, ref in stage.inputs.items():
                if "." in key:  # a dotted input name is the config key it sets, e.g. train.init_from
                    layers.append((f"{self.spec.source}: stage '{stage.name}' inputs.{key}",
                                   nest(key, str(self.input(ref, seed)))))
            layers.append((f"{self.spec.source}: stage '{stage.name}' seeds", {"seed": seed}))
            out[seed] = benchmarks.finalize(build_config(layers))
        return out

    def fingerprint(self, stage: StageSpec) -> str:
        """What decides whether a stage's recorded outputs are still valid."""
        what: dict[str, Any] = {"kind": stage.kind, "inputs": self._input_fingerprints(stage),
                                "code": self.code}
        if stage.kind == "train":
            cfgs = self.train_configs(stage) if all(
                (self.results.get(d) or self.recorded(d)) for d in stage.depends_on()) else {}
            what["configs"] = {s: without_tracking(c) for s, c in cfgs.items()}
            what["evaluate"] = bool(stage.params.get("evaluate", True))
        elif stage.kind == "sweep":
            what["sweep"] = read_yaml(resolve_path(stage.params["sweep"]))
            what["base"] = stage.params.get("base")
            what["seeds"] = stage.params.get("seeds")
            what["sets"] = {k: v for k, v in flat_sets(
                {**self.spec.overrides, **(stage.params.get("set") or {})}, self.cli_sets).items()
                if not k.startswith("tracking.")}
        else:
            what["params"] = stage.params
            what["sets"] = {k: v for k, v in flat_sets(
                {**self.spec.overrides, **(stage.params.get("set") or {})}, self.cli_sets).items()
                if not k.startswith("tracking.")}
        return digest(what)

    # -- the run --------------------------------------------------------------------------------
    def run(self, only: str | None = None, force: tuple[str, ...] = ()) -> int:
        """Run every stage (or just `only`); returns a process exit code."""
        if only is not None:
            self.spec.stage(only)
        self.forced = set(force)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self._close_stale_run()
        # every invocation is a run of its own (the stale one was just closed)
        self.run_id, _ = resume_or_start_run(
            self.tracker, self.out_dir / "mlflow_run_id", f"pipeline-{self.spec.name}",
            tags={"kind": "pipeline", "pipeline": self.spec.name,
                  "code_version": self.code or code_version()}, resume=False)
        self.tracker.log_text(self.run_id, resolve_path(self.spec.source).read_text(), "pipeline.yaml")
        self.tracker.log_params(self.run_id, {"pipeline.source": self.spec.source,
                                              "pipeline.sets": json.dumps(self.cli_sets)})
        print(f"[pipeline] {self.spec.name}: MLflow run {self.run_id} ({self.tracker.uri})", flush=True)
        if self.ray_address:
            from platform.cluster import init_ray

            init_ray(self.ray_address)
        failed = None
        t0 = time.time()
        try:
            for stage in self.spec.stages:
                if only is not None and stage.name != only:
                    continue
                ok = self.run_stage(stage, force=stage.name in force)
                if not ok:
                    failed = stage.name
                    break
        except BaseException:
            self.tracker.end_run(self.run_id, "KILLED")
            raise
        self.tracker.log_metrics(self.run_id, {"pipeline/wall_s": time.time() - t0})
        if failed:
            self.tracker.end_run(self.run_id, "FAILED")
            print(f"[pipeline] stage '{failed}' failed; fix it and retry it alone with: "
                  f"python -m platform.pipeline {self.spec.source} --only {failed}", flush=True)
            return 1
        if only is None:
            self.register_champion()
        self.tracker.end_run(self.run_id, "FINISHED")
        print(f"[pipeline] {self.spec.name}: done in {time.time() - t0:.0f}s; outputs in {self.out_dir}")
        return 0

    def champion(self) -> dict | None:
        """The best seed of the train stages that recorded a checkpoint and metrics, by their
        benchmark's primary metric and mode: {stage, seed, checkpoint, run_id, metric, value}."""
        from platform.pipeline.stages import stage_metrics

        best, best_score = None, None
        for stage in self.spec.stages:
            res = self.results.get(stage.name)
            if stage.kind != "train" or res is None:
                continue
            names = stage_metrics(self, [stage.name])
            sign = 1.0 if names.mode == "max" else -1.0
            for key, ckpt in (res.outputs.get("checkpoint") or {}).items():
                value = (res.outputs.get("metrics") or {}).get(key, {}).get(names.primary)
                if value is None or not Path(ckpt).is_dir():
                    continue
                if best_score is None or sign * value > best_score:
                    best_score = sign * value
                    best = {"stage": stage.name, "seed": key.removeprefix("seed"), "checkpoint": ckpt,
                            "run_id": res.seed_runs.get(key, ""), "metric": names.primary, "value": value}
        return best

    def register_champion(self) -> int | None:
        """Register the champion's checkpoint as model `pipeline-<name>`, alias `champion`
        (best effort: a missing metric or a store that refuses is printed and skipped)."""
        from platform.dashboard import register_champion

        try:
            best = self.champion()
        except Exception as err:  # noqa: BLE001 - the registry never fails a finished pipeline
            print(f"[pipeline] no champion registered ({type(err).__name__}: {err})", flush=True)
            return None
        if best is None:
            print("[pipeline] no train stage recorded a checkpoint with its primary metric: "
                  "no champion registered", flush=True)
            return None
        tags = {"source_run_id": best["run_id"], "setting": f"{best['stage']},seed={best['seed']}",
                "stage": best["stage"], "seed": best["seed"], best["metric"]: f"{best['value']:.4g}"}
        return register_champion(self.tracker, f"pipeline-{self.spec.name}", self.run_id, best["checkpoint"],
                                 tags, f"best checkpoint of pipeline {self.spec.name} by {best['metric']}")

    def _close_stale_run(self) -> None:
        """Mark the previous invocation's run KILLED if it never ended (the process died)."""
        path = self.out_dir / "mlflow_run_id"
        if not path.is_file():
            return
        old = path.read_text().strip()
        # retried like every run lookup: a brief 503 must not leave the dead run RUNNING
        if not old or not self.tracker.run_exists(old):
            return
        run = self.tracker.client.get_run(old)
        if run.info.status == "RUNNING":
            self.tracker.end_run(old, "KILLED")
            for child in self.tracker.client.search_runs(
                    [self.tracker.experiment_id], f"tags.pipeline_run_id = '{old}'"):
                if child.info.status == "RUNNING":
                    self.tracker.end_run(child.info.run_id, "KILLED")

    def run_stage(self, stage: StageSpec, force: bool = False) -> bool:
        """Run or skip one stage, as a nested MLflow run; False if it failed."""
        fp = self.fingerprint(stage)
        prev = self.recorded(stage.name)
        tags = {"kind": "pipeline_stage", "pipeline": self.spec.name, "stage": stage.name,
                "stage_kind": stage.kind, "pipeline_run_id": self.run_id, "fingerprint": fp}
        if not force and prev is not None and prev.fingerprint == fp and outputs_exist(prev.outputs):
            run_id = self.tracker.start_run(stage.name, parent_run_id=self.run_id,
                                            tags={**tags, "skipped": "true", "reused_from": prev.run_id})
            if stage.kind == "train":
                self._log_reused_seeds(stage, prev, run_id)
            self.tracker.end_run(run_id)
            self.results[stage.name] = prev
            print(f"[pipeline] {stage.name}: unchanged (fingerprint {fp}), skipped", flush=True)
            return True
        print(f"[pipeline] {stage.name}: running ({stage.kind}, fingerprint {fp})", flush=True)
        run_id = self.tracker.start_run(stage.name, parent_run_id=self.run_id, tags=tags)
        t0 = time.time()
        try:
            result = EXECUTORS[stage.kind](self, stage, fp, run_id)
        except Exception as err:
            import traceback

            traceback.print_exc()
            self.tracker.set_tags(run_id, {"error": f"{type(err).__name__}: {err}"[:5000]})
            self.tracker.end_run(run_id, "FAILED")
            return False
        except BaseException:
            self.tracker.end_run(run_id, "KILLED")
            raise
        result.run_id = run_id
        result.wall_s = time.time() - t0
        self._record(stage.name, result)
        self.results[stage.name] = result
        self.tracker.log_metrics(run_id, {"stage/wall_s": time.time() - t0})
        self.tracker.end_run(run_id)
        print(f"[pipeline] {stage.name}: finished in {time.time() - t0:.0f}s", flush=True)
        return True

    def seed_tags(self, stage: StageSpec, seed: int, cfg: ExperimentConfig) -> dict[str, str]:
        """The tags of a per-seed run (the compare stage finds a night's seeds by them)."""
        return {"kind": "pipeline_seed", "pipeline": self.spec.name, "stage": stage.name,
                "seed": str(seed), "pipeline_run_id": self.run_id, "config_digest": config_digest(cfg),
                "policy": cfg.policy}

    def _log_reused_seeds(self, stage: StageSpec, prev: StageResult, stage_run: str) -> None:
        """A skipped train stage still shows this night's values (tagged as reused)."""
        for key, ckpt in prev.outputs.get("checkpoint", {}).items():
            seed = int(key.removeprefix("seed"))
            cfg = from_resolved_dict(read_yaml(Path(ckpt) / "config.yaml"))
            run_id = self.tracker.start_run(f"{stage.name}-seed{seed}", parent_run_id=stage_run, tags={
                **self.seed_tags(stage, seed, cfg), "reused": "true",
                "reused_from": prev.seed_runs.get(key, "")})
            metrics = prev.outputs.get("metrics", {}).get(key, {})
            self.tracker.log_metrics(run_id, metrics, cfg.train.max_steps)
            self.tracker.end_run(run_id)


def default_out_dir(spec: PipelineSpec) -> Path:
    """`runs/pipelines/<name>` under the repo root."""
    return PROJECT_ROOT / "runs" / "pipelines" / spec.name
