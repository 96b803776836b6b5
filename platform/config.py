"""Typed experiment configs: dataclasses <- a YAML file <- `--set a.b=value` overrides. Strict.

An unknown key, a wrong type or an out-of-range value stops with a `ConfigError` naming the
source (file or `--set`), the dotted key and, for unknown keys, the nearest valid key.
The model section is typed by the registered policy (`policy`) and starts from its preset
(`model_preset`), so `model.mgf.mask_ratio` is checked by the model's own dataclass.
"""

from __future__ import annotations

import dataclasses
import difflib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from platform.data.calvin import CalvinDataConfig
from platform.data.libero import LiberoDataConfig
from platform.envs.calvin_env import CalvinEnvConfig
from platform.envs.playtable.config import PlayTableConfig
from platform.eval.libero_protocol import LiberoEvalConfig

PROJECT_ROOT = Path(__file__).resolve().parent.parent


class ConfigError(ValueError):
    """A config problem, phrased for the person who wrote the config."""


@dataclass
class CollectConfig:
    """Play-data collection on the built-in play table (skipped for real datasets)."""

    frames_train: int = 6000  # total frames of play in `training/`
    frames_val: int = 0  # frames in `validation/` (0: none)
    parts: int = 2  # collection parts, run in parallel as Ray tasks
    lang_fraction: float = 0.01  # labelled windows per frame; CALVIN has about 1 %
    tasks_per_episode: int = 8  # tasks chained into one unsegmented episode
    home_prob: float = 0.0  # chance of returning near the reset pose between tasks
    action_noise: float = 0.0  # DART-style noise on executed expert actions (labels stay clean)
    seed: int = 0

    def __post_init__(self) -> None:
        if self.frames_train < 100:
            raise ValueError(f"frames_train must be >= 100, got {self.frames_train}")
        if self.frames_val < 0:
            raise ValueError(f"frames_val must be >= 0, got {self.frames_val}")
        if self.parts < 1:
            raise ValueError(f"parts must be >= 1, got {self.parts}")
        if not 0.0 <= self.lang_fraction <= 1.0:
            raise ValueError(f"lang_fraction must be in [0, 1], got {self.lang_fraction}")
        if self.tasks_per_episode < 1:
            raise ValueError(f"tasks_per_episode must be >= 1, got {self.tasks_per_episode}")
        if not 0.0 <= self.home_prob <= 1.0:
            raise ValueError(f"home_prob must be in [0, 1], got {self.home_prob}")
        if not 0.0 <= self.action_noise <= 1.0:
            raise ValueError(f"action_noise must be in [0, 1], got {self.action_noise}")


@dataclass
class DataConfig:
    """Where training windows come from."""

    benchmark: str = "playtable"  # playtable: collected here; calvin: a downloaded split
    root: str = "data"  # where collected play-table datasets live (relative: to the repo)
    calvin: CalvinDataConfig = field(default_factory=lambda: CalvinDataConfig(path=""))
    collect: CollectConfig = field(default_factory=CollectConfig)
    libero: LiberoDataConfig = field(default_factory=LiberoDataConfig)  # benchmark: libero

    def __post_init__(self) -> None:
        if self.benchmark not in ("playtable", "calvin", "libero"):
            raise ValueError(
                f"benchmark must be 'playtable', 'calvin' or 'libero', got {self.benchmark!r}"
            )


@dataclass
class TrainConfig:
    """Optimisation (paper Tab. hyperparameters: AdamW, betas (0.9, 0.9), weight decay 0.05)."""

    max_steps: int = 1000
    batch_vis: int = 32  # play windows with image goals per step
    batch_lang: int = 32  # language-labelled windows per step
    lr: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.9)
    weight_decay: float = 0.05
    warmup_steps: int = 50  # linear warm-up from lr * warmup_start_factor
    warmup_start_factor: float = 0.1
    final_lr_factor: float = 0.01  # cosine decay to lr * final_lr_factor at max_steps
    ema_decay: float = 0.999  # upper bound of the EMA decay (authors' code)
    ema_power: float = 2.0 / 3.0  # decay warm-up 1 - (1 + step)^-power (authors' code)
    checkpoint_every: int = 250
    log_every: int = 25
    num_threads: int = 0  # torch threads; 0: leave torch's default
    num_workers: int = 0  # DataLoader workers; sampling from memmaps is cheap
    accelerator: str = "auto"
    precision: str = "32-true"
    grad_clip: float = 1.0
    # start from another run's weights (a checkpoint, checkpoints/ or run dir), e.g. a
    # pretraining stage; optimiser and step start fresh. init_weights: "ema" or "weights"
    init_from: str = ""
    init_weights: str = "ema"

    def __post_init__(self) -> None:
        if self.init_weights not in ("ema", "weights"):
            raise ValueError(f"init_weights must be 'ema' or 'weights', got {self.init_weights!r}")
        for name in ("max_steps", "batch_vis", "checkpoint_every", "log_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.batch_lang < 0:
            raise ValueError(f"batch_lang must be >= 0, got {self.batch_lang}")
        if not 0.0 < self.lr < 1.0:
            raise ValueError(f"lr must be in (0, 1), got {self.lr}")
        if not all(0.0 <= b < 1.0 for b in self.betas):
            raise ValueError(f"betas must be in [0, 1), got {self.betas}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in [0, 1), got {self.ema_decay}")
        if self.warmup_steps < 0:
            raise ValueError(f"warmup_steps must be >= 0, got {self.warmup_steps}")


@dataclass
class EvalConfig:
    """CALVIN chain evaluation (play table or the official calvin_env) and LIBERO suites."""

    num_chains: int = 20
    chain_length: int = 5
    max_steps_per_task: int = 360  # CALVIN's EP_LEN
    execute_steps: int = 10  # actions of each predicted chunk run open-loop (authors' code)
    num_workers: int = 2  # Ray actors, one environment each
    worker_cpus: float = 0.0  # CPUs each actor reserves; 0 lets actors share a trial's cores
    instructions: str = "val"  # val: CALVIN's held-out sentence per task; train: a training one
    seed: int = 0
    max_worker_restarts: int = 3  # a crashed actor is replaced and its chain rerun
    libero: LiberoEvalConfig = field(default_factory=LiberoEvalConfig)  # benchmark: libero
    # where CALVIN chains run: playtable | calvin_env (the official simulator) | auto (calvin_env
    # for data.benchmark calvin, else the play table)
    benchmark: str = "auto"
    # official: CALVIN's get_sequences (calvin.md 2.2); playtable: the play table's own chain
    # generator (its task set); auto: official on calvin_env, playtable on the play table
    sequences: str = "auto"
    calvin_env: CalvinEnvConfig = field(default_factory=CalvinEnvConfig)  # benchmark: calvin_env

    def __post_init__(self) -> None:
        for name in ("num_chains", "chain_length", "max_steps_per_task", "execute_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.num_workers < 1:
            raise ValueError(f"num_workers must be >= 1, got {self.num_workers}")
        if self.instructions not in ("val", "train"):
            raise ValueError(f"instructions must be 'val' or 'train', got {self.instructions!r}")
        if self.benchmark not in ("auto", "playtable", "calvin_env"):
            raise ValueError(f"benchmark must be 'auto', 'playtable' or 'calvin_env', got {self.benchmark!r}")
        if self.sequences not in ("auto", "official", "playtable"):
            raise ValueError(f"sequences must be 'auto', 'official' or 'playtable', got {self.sequences!r}")


@dataclass
class TrackingConfig:
    """MLflow: a local SQLite store in the repo by default, or any tracking server URI."""

    uri: str = ""  # empty: sqlite:///<repo>/mlflow.db
    experiment: str = "mdt"

    def resolved_uri(self) -> str:
        """The tracking URI to use."""
        return self.uri or f"sqlite:///{PROJECT_ROOT / 'mlflow.db'}"


@dataclass
class ExperimentConfig:
    """One training + evaluation run."""

    name: str = "experiment"
    seed: int = 0
    policy: str = "mdt"  # a key of models.registry.REGISTRY
    model_preset: str = "smoke"  # a preset of that policy
    model: Any = None  # the policy's config dataclass, filled from the preset
    env: PlayTableConfig = field(default_factory=PlayTableConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    output_dir: str = "runs"  # relative paths are under the repo root


# ---------------------------------------------------------------------------------------------
# Loading


def _policy_spec(name: str, source: str):
    from models.registry import REGISTRY

    if name not in REGISTRY:
        raise ConfigError(
            f"{source}: unknown policy {name!r} at key 'policy'{suggest(name, REGISTRY)}"
        )
    return REGISTRY[name]


def suggest(key: str, valid) -> str:
    close = difflib.get_close_matches(key, list(valid), n=1, cutoff=0.0)
    options = ", ".join(sorted(valid))
    return f"; did you mean {close[0]!r}? (valid: {options})" if close else ""


def _field_types(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _coerce(value: Any, tp: Any, key: str, source: str) -> Any:
    """Check `value` against the annotation `tp`; return it converted (list -> tuple, int -> float)."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, key, source)
            except ConfigError as err:
                errors.append(str(err))
        raise ConfigError(errors[0])
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list | tuple):
            raise _type_error(value, tp, key, source)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], key, source) for v in value)
        if len(value) != len(args):
            raise ConfigError(
                f"{source}: key '{key}' needs {len(args)} values, got {len(value)}: {value!r}"
            )
        return tuple(_coerce(v, a, key, source) for v, a in zip(value, args, strict=True))
    if origin is list:
        (arg,) = typing.get_args(tp) or (Any,)
        if not isinstance(value, list | tuple):
            raise _type_error(value, tp, key, source)
        return [_coerce(v, arg, key, source) for v in value]
    if tp is Any:
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise _type_error(value, tp, key, source)
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise _type_error(value, tp, key, source)
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise _type_error(value, tp, key, source)
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise _type_error(value, tp, key, source)
        return value
    raise ConfigError(f"{source}: key '{key}' has an unsupported type {tp!r}")


def _type_error(value: Any, tp: Any, key: str, source: str) -> ConfigError:
    name = getattr(tp, "__name__", str(tp))
    return ConfigError(
        f"{source}: key '{key}' expects {name}, got {type(value).__name__} {value!r}"
    )


def _merge(obj: Any, updates: dict, source: str, prefix: str, origins: dict[str, str]) -> Any:
    """Apply a nested dict of updates to dataclass `obj`, strictly; return a new instance."""
    if not isinstance(updates, dict):
        raise ConfigError(
            f"{source}: key '{prefix.rstrip('.')}' expects a mapping, got {updates!r}"
        )
    hints = _field_types(type(obj))
    names = [f.name for f in dataclasses.fields(obj)]
    kwargs = {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj) if f.init}
    for key, value in updates.items():
        dotted = prefix + str(key)
        if key not in names:
            valid = [prefix + n for n in names]
            raise ConfigError(f"{source}: unknown key '{dotted}'{suggest(dotted, valid)}")
        current = kwargs[key]
        if dataclasses.is_dataclass(current) and not isinstance(current, type):
            kwargs[key] = _merge(current, value, source, dotted + ".", origins)
        else:
            kwargs[key] = _coerce(value, hints[key], dotted, source)
            origins[dotted] = source
    return _rebuild(type(obj), kwargs, prefix, origins)


def _rebuild(cls, kwargs: dict, prefix: str, origins: dict[str, str]) -> Any:
    try:
        return cls(**kwargs)
    except ValueError as err:
        if isinstance(err, ConfigError):
            raise
        culprit = _culprit(str(err), kwargs, prefix, origins)
        raise ConfigError(f"{origins.get(culprit, 'defaults')}: invalid value for '{culprit}': {err}") from err


def _culprit(message: str, kwargs: dict, prefix: str, origins: dict[str, str]) -> str:
    """The dotted key a validation message is about (the field it names, else the last set)."""
    named = [k for k in kwargs if k in message]
    if named:
        return prefix + max(named, key=len)
    mine = [k for k in origins if k.startswith(prefix)]
    return mine[-1] if mine else prefix.rstrip(".")


def parse_overrides(items: list[str]) -> list[tuple[str, Any]]:
    """`["a.b=1", ...]` -> `[("a.b", 1), ...]`, values parsed as YAML scalars/lists."""
    out = []
    for item in items:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected key=value, e.g. model.mgf.mask_ratio=0.5")
        key, raw = item.split("=", 1)
        try:
            value = yaml.safe_load(raw) if raw != "" else ""
        except yaml.YAMLError as err:
            raise ConfigError(f"--set {item!r}: value is not valid YAML: {err}") from err
        out.append((key.strip(), value))
    return out


def nest(dotted: str, value: Any) -> dict:
    out: dict = {}
    node = out
    parts = dotted.split(".")
    for part in parts[:-1]:
        node = node.setdefault(part, {})
    node[parts[-1]] = value
    return out


def _deep_update(base: dict, extra: dict) -> dict:
    for key, value in extra.items():
        if isinstance(value, dict) and isinstance(base.get(key), dict):
            _deep_update(base[key], value)
        else:
            base[key] = value
    return base


def read_yaml(path: str | Path) -> dict:
    """Read a YAML mapping, with errors that name the file."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: config file not found")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as err:
        raise ConfigError(f"{path}: not valid YAML: {err}") from err
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level, got {type(data).__name__}")
    return data


def build_config(layers: list[tuple[str, dict]]) -> ExperimentConfig:
    """Build an ExperimentConfig from (source, nested dict) layers applied in order."""
    origins: dict[str, str] = {}
    cfg = ExperimentConfig()
    # `policy` and `model_preset` decide the type and start of `model`: read them first.
    policy, preset, preset_src = cfg.policy, cfg.model_preset, "defaults"
    for source, data in layers:
        if "policy" in data:
            policy = _coerce(data["policy"], str, "policy", source)
        if "model_preset" in data:
            preset = _coerce(data["model_preset"], str, "model_preset", source)
            preset_src = source
    spec = _policy_spec(policy, "config")
    if preset not in spec.presets:
        raise ConfigError(
            f"{preset_src}: unknown model_preset {preset!r} for policy {policy!r}"
            f"{suggest(preset, spec.presets)}"
        )
    cfg = dataclasses.replace(cfg, policy=policy, model_preset=preset, model=spec.presets[preset]())
    for source, data in layers:
        data = {k: v for k, v in data.items() if k not in ("policy", "model_preset")}
        cfg = _merge_experiment(cfg, data, source, origins)
    return cfg


def _merge_experiment(cfg: ExperimentConfig, data: dict, source: str, origins: dict) -> ExperimentConfig:
    model_updates = data.pop("model", None)
    if model_updates is not None:
        cfg.model = _merge(cfg.model, model_updates, source, "model.", origins)
    return _merge(cfg, data, source, "", origins)


def load_config(path: str | Path | None, overrides: list[str] | None = None) -> ExperimentConfig:
    """Load a config file and apply `--set` overrides; raise ConfigError on any problem."""
    layers: list[tuple[str, dict]] = []
    if path is not None:
        layers.append((str(path), read_yaml(path)))
    return build_config(layers + override_layers(overrides or []))


def cli_config(path: str | Path | None, overrides: list[str]) -> ExperimentConfig:
    """Load and finalize a config for a CLI; on a config problem print it and exit with 2."""
    import sys

    try:
        return finalize(load_config(path, overrides))
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None


def override_layers(items: list[str]) -> list[tuple[str, dict]]:
    """`--set key=value` items as (source, nested dict) config layers."""
    return [(f"--set {k}", nest(k, v)) for k, v in parse_overrides(items)]


def to_dict(cfg: Any) -> dict:
    """A plain nested dict of a config (tuples as lists), for YAML and MLflow."""

    def convert(value: Any) -> Any:
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            return {f.name: convert(getattr(value, f.name)) for f in dataclasses.fields(value)}
        if isinstance(value, tuple | list):
            return [convert(v) for v in value]
        return value

    return convert(cfg)


def flatten(data: dict, prefix: str = "") -> dict[str, Any]:
    """`{"a": {"b": 1}}` -> `{"a.b": 1}`."""
    out: dict[str, Any] = {}
    for key, value in data.items():
        if isinstance(value, dict):
            out.update(flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def dump_yaml(cfg: ExperimentConfig) -> str:
    """The resolved config as YAML; loading it back gives the same config."""
    return yaml.safe_dump(to_dict(cfg), sort_keys=False)


def from_resolved_dict(data: dict, source: str = "config.yaml") -> ExperimentConfig:
    """Rebuild an ExperimentConfig from a resolved dict (as saved with every run)."""
    return build_config([(source, data)])


def resolve_path(path: str) -> Path:
    """Relative paths in configs are relative to the repo root."""
    p = Path(path)
    return p if p.is_absolute() else PROJECT_ROOT / p


# Bumped whenever the 34-task table's scene or expert changes what it collects, so that stale
# datasets are not reused (2: button and LED moved, slow push ends). The 8-task table's data
# stayed bit-identical through those changes (800 frames compared against the previous
# commit), so its key keeps its old form and existing datasets stay valid.
PLAYTABLE_34_LAYOUT = 2


def playtable_dataset_dir(cfg: ExperimentConfig) -> Path:
    """Where the play-table dataset for this env + collection config lives (content-addressed)."""
    import hashlib
    import json

    key_fields = {"env": to_dict(cfg.env), "collect": to_dict(cfg.data.collect)}
    if cfg.env.task_set == "all":
        key_fields["layout"] = PLAYTABLE_34_LAYOUT
    key = json.dumps(key_fields, sort_keys=True)
    digest = hashlib.sha1(key.encode()).hexdigest()[:10]
    return resolve_path(cfg.data.root) / f"playtable_{digest}"


def finalize(cfg: ExperimentConfig) -> ExperimentConfig:
    """Fill derived fields: the reader's chunk length and foresight come from the model."""
    if cfg.data.benchmark == "libero":
        return _finalize_libero(cfg)
    calvin = cfg.data.calvin
    path = calvin.path
    if cfg.data.benchmark == "playtable":
        path = str(playtable_dataset_dir(cfg))
    elif not path:
        raise ConfigError("config: data.calvin.path must name a CALVIN split root for benchmark 'calvin'")
    # a policy without an MGF section (e.g. distill_d) keeps the reader's default foresight
    mgf = getattr(cfg.model, "mgf", None)
    foresight = mgf.foresight if mgf is not None else calvin.foresight
    calvin = dataclasses.replace(
        calvin, path=path, action_chunk=cfg.model.action_chunk, foresight=foresight
    )
    return dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, calvin=calvin))


def _finalize_libero(cfg: ExperimentConfig) -> ExperimentConfig:
    """LIBERO: path required; chunk and foresight from the model; action-free reaches the model."""
    lib = cfg.data.libero
    if not lib.path:
        raise ConfigError("config: data.libero.path must name LIBERO demo files for benchmark 'libero'")
    mgf = getattr(cfg.model, "mgf", None)
    lib = dataclasses.replace(
        lib, path=str(resolve_path(lib.path)), action_chunk=cfg.model.action_chunk,
        foresight=mgf.foresight if mgf is not None else lib.foresight,
    )
    model = cfg.model
    if lib.action_free:
        if not hasattr(model, "action_free"):
            raise ConfigError(f"config: data.libero.action_free needs a policy with an action-free "
                              f"mode (model.action_free); {cfg.policy!r} has none")
        model = dataclasses.replace(model, action_free=True)
    ev = cfg.eval
    if not ev.libero.suite and lib.suite:
        ev = dataclasses.replace(ev, libero=dataclasses.replace(ev.libero, suite=lib.suite))
    return dataclasses.replace(cfg, model=model, eval=ev, data=dataclasses.replace(cfg.data, libero=lib))
