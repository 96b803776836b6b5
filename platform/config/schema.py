"""The experiment config: typed dataclasses <- YAML files <- `--set a.b=value` overrides. Strict.

The model section is typed by the registered policy (`policy`) and starts from its preset
(`model_preset`), so `model.mgf.mask_ratio` is checked by the model's own dataclass. The
benchmark-specific sections come from config-only modules beside this one; which benchmark a
run uses, and the fields derived from it, are the benchmark registry's business
(`platform.benchmarks.finalize`).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from platform.config.calvin import CalvinDataConfig, CalvinEnvConfig
from platform.config.lerobot import LeRobotDataConfig
from platform.config.libero import LiberoDataConfig, LiberoEvalConfig
from platform.config.loader import (
    ConfigError,
    Layer,
    coerce,
    config_layers,
    load_yaml,
    merge,
    suggest,
    to_dict,
)
from platform.config.playtable import CollectConfig, PlayTableConfig
from platform.config.sections import Extensible
from platform.paths import PROJECT_ROOT


@dataclass
class DataConfig(Extensible):
    """Where training windows come from."""

    # a registered benchmark with training data: playtable (collected here), calvin (a
    # downloaded split), libero (HDF5 demonstrations); see platform/benchmarks
    benchmark: str = "playtable"
    root: str = "data"  # where collected play-table datasets live (relative: to the repo)
    calvin: CalvinDataConfig = field(default_factory=lambda: CalvinDataConfig(path=""))
    collect: CollectConfig = field(default_factory=CollectConfig)
    libero: LiberoDataConfig = field(default_factory=LiberoDataConfig)  # benchmark: libero
    lerobot: LeRobotDataConfig = field(default_factory=LeRobotDataConfig)  # benchmark: lerobot
    ext: dict[str, Any] = field(default_factory=dict, repr=False)  # registered extra sections

    def __post_init__(self) -> None:
        self._fill_extensions()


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
    num_threads: int = 0  # torch threads (of each training worker); 0: leave torch's default
    # DataLoader worker processes (of each training worker); sampling from memmaps is cheap.
    # Before Ray Train this was `train.num_workers` (see migrate_train_section)
    loader_workers: int = 0
    # data-parallel training on Ray Train (platform/train_ray.py): 1 trains in this process as
    # always; N > 1 runs N workers (one TorchTrainer gang, DDP) on this machine's local Ray or
    # the cluster of --ray-address, each taking 1/N of every step's global batch, so
    # batch_vis and batch_lang must divide by N (platform/data/batching.py: shard_rows)
    num_workers: int = 1
    use_gpu: bool = False  # Ray Train workers: one GPU each (NCCL); False: CPU workers (gloo)
    # Ray resources each worker reserves, e.g. {CPU: 8, GPU: 1}; {}: 1 CPU (and 1 GPU with use_gpu)
    resources_per_worker: dict[str, float] = field(default_factory=dict)
    strategy: str = "ddp"  # the only one: DistributedDataParallel (ray.train.lightning.RayDDPStrategy)
    max_failures: int = 2  # a dead worker restarts the gang from the last checkpoint this often
    # on a GPU with loader_workers 0: DataLoader workers preparing batches ahead (each keeps
    # prefetch_factor ready) and page-locked batches, so host-to-device copies overlap the step
    gpu_num_workers: int = 2
    prefetch_factor: int = 2
    pin_memory: str = "auto"  # auto: on when training on a GPU; on; off
    # AdamW as one fused kernel (CPU and CUDA): same update, about 2x faster on 88 M parameters
    # on a CPU (benchmarks/perf_targets.py --switches); false: torch's default implementation
    fused_adamw: bool = True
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
        # each of these silently corrupts training when out of range (a negative grad_clip
        # reverses the gradient in clip_grad_norm_, a negative weight decay grows the weights)
        for name, ok, why in (
            ("grad_clip", self.grad_clip >= 0.0, "must be >= 0 (0: no clipping)"),
            ("weight_decay", self.weight_decay >= 0.0, "must be >= 0"),
            ("warmup_start_factor", 0.0 <= self.warmup_start_factor <= 1.0, "must be in [0, 1]"),
            ("final_lr_factor", 0.0 <= self.final_lr_factor <= 1.0, "must be in [0, 1]"),
            ("ema_power", self.ema_power > 0.0, "must be > 0"),
            ("num_threads", self.num_threads >= 0, "must be >= 0 (0: torch's default)"),
            ("loader_workers", self.loader_workers >= 0, "must be >= 0"),
            ("num_workers", self.num_workers >= 1, "must be >= 1 (1: train in this process)"),
            ("max_failures", self.max_failures >= -1, "must be >= -1 (-1: restart without limit)"),
        ):
            if not (ok and math.isfinite(getattr(self, name))):
                raise ValueError(f"{name} {why}, got {getattr(self, name)}")
        if self.pin_memory not in ("auto", "on", "off"):
            raise ValueError(f"pin_memory must be 'auto', 'on' or 'off', got {self.pin_memory!r}")
        if self.gpu_num_workers < 0 or self.prefetch_factor < 1:
            raise ValueError(f"need gpu_num_workers >= 0 and prefetch_factor >= 1, got "
                             f"{self.gpu_num_workers}, {self.prefetch_factor}")
        if self.strategy != "ddp":
            raise ValueError(f"strategy must be 'ddp', got {self.strategy!r}")
        bad = {k: v for k, v in self.resources_per_worker.items()
               if not isinstance(k, str) or isinstance(v, bool) or not isinstance(v, int | float)
               or not (math.isfinite(v) and v >= 0)}
        if bad:
            raise ValueError(f"resources_per_worker must map resource names to numbers >= 0, got {bad}")


@dataclass
class EvalConfig(Extensible):
    """Evaluation: CALVIN chains (play table or the official calvin_env) and LIBERO suites."""

    num_chains: int = 50  # 20 chains cannot tell 0.25 from 0.6 success (Wilson +-0.2)
    # evaluate the chains with index in [first_chain, first_chain + num_chains): each chain is
    # the one a full run gives at its index (a sequential sweep's later rounds)
    first_chain: int = 0
    chain_length: int = 5
    max_steps_per_task: int = 360  # CALVIN's EP_LEN
    execute_steps: int = 10  # actions of each predicted chunk run open-loop (authors' code)
    num_workers: int = 2  # Ray actors
    # environments per actor: the policy steps all num_workers x envs_per_worker environments
    # with one batched forward per round (platform/eval/multi_env.py); 1 = one env per actor
    envs_per_worker: int = 1
    # the actors step in this many turns: while one group's environments run their chunks,
    # the policy acts for the next group, so inference and simulation overlap (1: every
    # environment in one forward per round, the policy and the actors waiting on each other)
    pipeline_groups: int = 2
    worker_cpus: float = 0.0  # CPUs each actor reserves; 0 lets actors share a trial's cores
    instructions: str = "val"  # val: CALVIN's held-out sentence per task; train: a training one
    seed: int = 0
    max_worker_restarts: int = 3  # a crashed actor is replaced and its chain rerun
    # torch threads inside each worker actor and for the policy's inference, whatever Ray
    # reserves: thread count and batch size change float reductions, and a rollout that
    # diverges once never comes back, so a checkpoint's score would depend on the machine
    worker_threads: int = 1
    inference_threads: int = 1
    # False: the policy acts on each environment's observation alone, so a chain's actions do
    # not depend on which other chains share the round (identical results with 1 or 8
    # workers); True batches the rows of all workers in one call (faster on a GPU, results
    # then vary with the worker count in the last float bits)
    batched_inference: bool = False
    libero: LiberoEvalConfig = field(default_factory=LiberoEvalConfig)  # benchmark: libero
    # the registered benchmark whose protocol evaluates the policy, e.g. calvin_env (CALVIN
    # chains on the official simulator); auto: the one that data.benchmark names for it
    benchmark: str = "auto"
    # official: CALVIN's get_sequences (docs/calvin.md, "Evaluation-sequence generator");
    # playtable: the play table's own chain generator (its task set); auto: official on
    # calvin_env, playtable on the play table
    sequences: str = "auto"
    calvin_env: CalvinEnvConfig = field(default_factory=CalvinEnvConfig)  # benchmark: calvin_env
    # rollout videos: the chains with index < record_chains (0: none) are recorded from the
    # static camera and written to <run dir>/videos/ (MLflow artifacts); only those chains
    # render every step. auto: mp4 where PyAV can encode H.264 (or MPEG-4), else gif
    record_chains: int = 2
    video_format: str = "auto"
    ext: dict[str, Any] = field(default_factory=dict, repr=False)  # registered extra sections

    def __post_init__(self) -> None:
        for name in ("num_chains", "chain_length", "max_steps_per_task", "execute_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("num_workers", "worker_threads", "inference_threads", "envs_per_worker",
                     "pipeline_groups"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not self.worker_cpus >= 0.0:
            raise ValueError(f"worker_cpus must be >= 0, got {self.worker_cpus}")
        if self.max_worker_restarts < 0:
            raise ValueError(f"max_worker_restarts must be >= 0, got {self.max_worker_restarts}")
        if self.instructions not in ("val", "train"):
            raise ValueError(f"instructions must be 'val' or 'train', got {self.instructions!r}")
        if self.sequences not in ("auto", "official", "playtable"):
            raise ValueError(f"sequences must be 'auto', 'official' or 'playtable', got {self.sequences!r}")
        if self.record_chains < 0:
            raise ValueError(f"record_chains must be >= 0, got {self.record_chains}")
        if self.first_chain < 0:
            raise ValueError(f"first_chain must be >= 0, got {self.first_chain}")
        if self.video_format not in ("auto", "mp4", "gif"):
            raise ValueError(f"video_format must be 'auto', 'mp4' or 'gif', got {self.video_format!r}")
        self._fill_extensions()


@dataclass
class TrackingConfig:
    """MLflow: a local SQLite store in the repo by default, or any tracking server URI."""

    uri: str = ""  # empty: sqlite:///<repo>/mlflow.db
    experiment: str = "mdt"
    # before anything starts, a server must answer within this many seconds
    connect_timeout_s: float = 5.0
    # MLflow's own HTTP client (MLFLOW_HTTP_REQUEST_TIMEOUT, _MAX_RETRIES, _BACKOFF_FACTOR,
    # set from here): its defaults (120 s, 7 retries, factor 2) block a call ~4 minutes
    http_timeout_s: int = 10
    http_max_retries: int = 2
    http_backoff_factor: int = 1
    # training metrics go to <run>/tracking/metrics.jsonl and a background writer; while the
    # server is down it retries every retry_s, and the end of a run waits flush_timeout_s for
    # it before leaving the rest to `python -m platform.replay <run dir>`
    retry_s: float = 2.0
    flush_timeout_s: float = 60.0

    def __post_init__(self) -> None:
        for name in ("connect_timeout_s", "http_timeout_s", "retry_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("http_max_retries", "http_backoff_factor", "flush_timeout_s"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")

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


def _policy_spec(name: str, source: str) -> Any:
    from models.registry import REGISTRY

    if name not in REGISTRY:
        raise ConfigError(
            f"{source}: unknown policy {name!r} at key 'policy'{suggest(name, REGISTRY)}"
        )
    return REGISTRY[name]


# TrainConfig's keys before Ray Train: a resolved config.yaml written then (every checkpoint
# and sweep plan of that time) holds all of them, and its num_workers counted DataLoader workers
_PRE_RAY_TRAIN_KEYS = frozenset({
    "max_steps", "batch_vis", "batch_lang", "lr", "betas", "weight_decay", "warmup_steps",
    "warmup_start_factor", "final_lr_factor", "ema_decay", "ema_power", "checkpoint_every",
    "log_every", "num_threads", "num_workers", "accelerator", "precision", "grad_clip"})
_RAY_TRAIN_KEYS = frozenset({"loader_workers", "use_gpu", "resources_per_worker", "strategy", "max_failures"})


def migrate_train_section(data: dict, source: str) -> dict:
    """`train.num_workers` used to count DataLoader workers. A resolved config of that time (it
    holds every TrainConfig key of then and none added since) keeps meaning what it meant: its
    value moves to `train.loader_workers` and training stays in one process. Elsewhere a 0 --
    the old default, impossible for the Ray Train worker count -- is a ConfigError naming the
    new key."""
    train = data.get("train")
    if not isinstance(train, dict) or "num_workers" not in train:
        return data
    if _PRE_RAY_TRAIN_KEYS <= set(train) and not _RAY_TRAIN_KEYS & set(train):
        rest = {k: v for k, v in train.items() if k != "num_workers"}
        return {**data, "train": {**rest, "loader_workers": train["num_workers"], "num_workers": 1}}
    if train["num_workers"] == 0:
        raise ConfigError(
            f"{source}: key 'train.num_workers' is now the number of Ray Train workers (>= 1; 1 "
            "trains in this process); the DataLoader worker count it used to be is "
            f"'train.loader_workers' (set train.loader_workers={train['num_workers']} instead)")
    return data


def build_config(layers: list[Layer]) -> ExperimentConfig:
    """Build an ExperimentConfig from (source, nested dict) layers applied in order."""
    origins: dict[str, str] = {}
    layers = [(source, migrate_train_section(data, source)) for source, data in layers]
    cfg = ExperimentConfig()
    # `policy` and `model_preset` decide the type and start of `model`: read them first.
    policy, preset, preset_src = cfg.policy, cfg.model_preset, "defaults"
    for source, data in layers:
        if "policy" in data:
            policy = coerce(data["policy"], str, "policy", source)
        if "model_preset" in data:
            preset = coerce(data["model_preset"], str, "model_preset", source)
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
        model_updates = data.pop("model", None)
        if model_updates is not None:
            cfg.model = merge(cfg.model, model_updates, source, "model.", origins)
        cfg = merge(cfg, data, source, "", origins)
    # checked on the final values: layers may set the batch and the worker count in any order
    tc = cfg.train
    for name in ("batch_vis", "batch_lang"):  # every rank takes an equal slice of the batch
        if getattr(tc, name) % tc.num_workers:
            raise ConfigError(
                f"{origins.get('train.num_workers', 'defaults')}: invalid value for 'train.num_workers': "
                f"train.{name} ({getattr(tc, name)}, from {origins.get('train.' + name, 'defaults')}) "
                f"must divide by train.num_workers ({tc.num_workers}): each worker takes an equal "
                "slice of every step's batch")
    return cfg


def load_config(path: str | Path | None, overrides: list[str] | None = None) -> ExperimentConfig:
    """Load a config file and apply `--set` overrides; raise ConfigError on any problem."""
    return build_config(config_layers(path, overrides))


def dump_yaml(cfg: ExperimentConfig) -> str:
    """The resolved config as YAML; loading it back gives the same config."""
    return yaml.safe_dump(to_dict(cfg), sort_keys=False)


def from_resolved_dict(data: dict, source: str = "config.yaml") -> ExperimentConfig:
    """Rebuild an ExperimentConfig from a resolved dict (as saved with every run)."""
    return build_config([(source, data)])


def from_yaml(text: str, source: str = "config.yaml") -> ExperimentConfig:
    """Rebuild an ExperimentConfig from resolved YAML text (a run's `config.yaml`)."""
    data = load_yaml(text)
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a mapping at the top level, got {type(data).__name__}")
    return from_resolved_dict(data, source)
