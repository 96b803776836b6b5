"""The pipeline file: named stages (`train`, `evaluate`, `sweep`, `compare`, `report`) with
explicit `inputs` (references `stage.output` to earlier stages) and fixed outputs per kind.

Parsed and checked (kinds, keys, references and their order) before anything runs.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from platform.config import ConfigError, read_yaml, suggest
from platform.paths import resolve_path

KINDS = ("train", "evaluate", "sweep", "compare", "scorecard", "report")
OUTPUTS = {  # what each kind produces; `inputs` may reference `stage.<output>`
    "train": ("checkpoint", "metrics", "units"),  # units: per seed, per-chain values (stats)
    "evaluate": ("metrics", "units"),
    "sweep": ("results",),
    "compare": ("result",),
    "scorecard": ("result", "markdown"),
    "report": ("html", "markdown"),
}
STAGE_KEYS = {  # keys a stage of each kind may have, besides name, kind, inputs, after
    "train": {"config", "set", "seeds", "evaluate", "paper", "label", "resources"},
    "evaluate": {"set", "paper", "label"},
    "sweep": {"sweep", "base", "set", "seeds"},
    "compare": {"metrics", "history", "k", "min_band", "effects"},
    "scorecard": {"claims", "title"},
    "report": {"title", "metrics"},
}
COMMON_KEYS = {"name", "kind", "inputs", "after", "description"}


@dataclass
class StageSpec:
    """One stage of a pipeline file."""

    name: str
    kind: str
    inputs: dict[str, Any] = field(default_factory=dict)  # name -> "stage.output" or a list
    after: list[str] = field(default_factory=list)  # ordering-only dependencies
    params: dict[str, Any] = field(default_factory=dict)  # the kind-specific keys

    def depends_on(self) -> list[str]:
        """Names of the stages this one needs, inputs first."""
        names = [ref.split(".")[0] for ref in refs(self.inputs)]
        return list(dict.fromkeys(names + list(self.after)))


@dataclass
class PipelineSpec:
    """A parsed pipeline file."""

    name: str
    stages: list[StageSpec]
    source: str
    description: str = ""
    seeds: tuple[int, ...] = (0,)
    overrides: dict[str, Any] = field(default_factory=dict)  # `set:` for every experiment stage
    fingerprint: tuple[str, ...] = ("config",)

    def stage(self, name: str) -> StageSpec:
        """The stage called `name`, or a ConfigError listing the valid names."""
        for s in self.stages:
            if s.name == name:
                return s
        raise ConfigError(f"{self.source}: no stage {name!r}{suggest(name, [s.name for s in self.stages])}")


def refs(inputs: dict[str, Any]) -> list[str]:
    """Every `stage.output` reference of a stage's inputs."""
    out = []
    for value in inputs.values():
        out.extend(value if isinstance(value, list) else [value])
    return out


def load_pipeline(path: str | Path) -> PipelineSpec:
    """Parse and check a pipeline file: kinds, keys, references and their order."""
    source = str(path)
    data = read_yaml(resolve_path(str(path)))
    top = {"name", "description", "seeds", "set", "fingerprint", "stages"}
    for key in data:
        if key not in top:
            raise ConfigError(f"{source}: unknown key '{key}'{suggest(key, top)}")
    if "name" not in data or not isinstance(data.get("stages"), list) or not data["stages"]:
        raise ConfigError(f"{source}: a pipeline needs 'name' and a non-empty list 'stages'")
    fp = tuple(data.get("fingerprint", ["config"]))
    if not set(fp) <= {"config", "code"} or "config" not in fp:
        raise ConfigError(f"{source}: 'fingerprint' must be [config] or [config, code], got {list(fp)}")
    seeds = data.get("seeds", [0])
    if not isinstance(seeds, list) or not seeds or not all(isinstance(s, int) for s in seeds):
        raise ConfigError(f"{source}: 'seeds' expects a non-empty list of ints, got {seeds!r}")
    stages: list[StageSpec] = []
    for i, raw in enumerate(data["stages"]):
        where = f"{source}: stages[{i}]"
        if not isinstance(raw, dict) or "name" not in raw or "kind" not in raw:
            raise ConfigError(f"{where}: each stage needs 'name' and 'kind'")
        name, kind = str(raw["name"]), raw["kind"]
        where = f"{source}: stage '{name}'"
        if kind not in KINDS:
            raise ConfigError(f"{where}: unknown kind {kind!r}{suggest(str(kind), KINDS)}")
        allowed = COMMON_KEYS | STAGE_KEYS[kind]
        for key in raw:
            if key not in allowed:
                raise ConfigError(f"{where}: unknown key '{key}' for a {kind} stage{suggest(key, allowed)}")
        if any(s.name == name for s in stages):
            raise ConfigError(f"{where}: duplicate stage name")
        inputs = raw.get("inputs") or {}
        if not isinstance(inputs, dict):
            raise ConfigError(f"{where}: 'inputs' expects a mapping name -> 'stage.output'")
        spec = StageSpec(name, kind, inputs, list(raw.get("after") or []),
                         {k: v for k, v in raw.items() if k in STAGE_KEYS[kind]})
        earlier = {s.name: s for s in stages}
        for ref in refs(inputs):
            stage_name, _, output = str(ref).partition(".")
            if stage_name not in earlier:
                raise ConfigError(f"{where}: input {ref!r} names no earlier stage"
                                  f"{suggest(stage_name, earlier) if earlier else ''}")
            valid = OUTPUTS[earlier[stage_name].kind]
            if output and output not in valid:
                raise ConfigError(f"{where}: input {ref!r}: a {earlier[stage_name].kind} stage has "
                                  f"outputs {', '.join(valid)}")
        for dep in spec.after:
            if dep not in earlier:
                raise ConfigError(f"{where}: 'after' names no earlier stage {dep!r}")
        if kind == "train" and "config" not in raw:
            raise ConfigError(f"{where}: a train stage needs 'config' (configs/<x>.yaml)")
        if kind == "sweep" and "sweep" not in raw:
            raise ConfigError(f"{where}: a sweep stage needs 'sweep' (sweeps/<x>.yaml)")
        if kind == "evaluate" and "checkpoint" not in inputs:
            raise ConfigError(f"{where}: an evaluate stage needs inputs.checkpoint: <train stage>.checkpoint")
        if kind == "scorecard":
            named = {str(r).partition(".")[0] for r in refs(inputs)}
            for entry in raw.get("claims") or []:
                for arm in ("treatment", "control"):
                    if isinstance(entry, dict) and entry.get(arm) not in named:
                        raise ConfigError(f"{where}: claim {entry.get('claim')!r}: {arm} "
                                          f"{entry.get(arm)!r} is not one of its inputs {sorted(named)}")
        stages.append(spec)
    return PipelineSpec(name=str(data["name"]), stages=stages, source=source,
                        description=str(data.get("description", "")), seeds=tuple(seeds),
                        overrides=dict(data.get("set") or {}), fingerprint=fp)


@dataclass
class StageResult:
    """What a finished stage recorded in its `stage.json`."""

    fingerprint: str
    outputs: dict[str, Any]
    run_id: str = ""
    seed_runs: dict[str, str] = field(default_factory=dict)  # seed -> MLflow run id
    wall_s: float = 0.0  # how long the stage ran (its last run)
