"""CALVIN's official simulator (`calvin_env`, a git checkout installed by hand) running CALVIN's
1000 official chains; no training data of its own (it evaluates policies trained on CALVIN)."""

from __future__ import annotations

from pathlib import Path

from platform.benchmarks.base import Benchmark
from platform.benchmarks.calvin_chains import (
    chain_metrics,
    chain_report,
    chain_units,
    eval_chains,
    evaluate_chains,
    sequence_mode,
)
from platform.benchmarks.playtable import instructions as playtable_instructions
from platform.config import ConfigError, ExperimentConfig
from platform.eval.scheduler import ActFn


def instructions(cfg: ExperimentConfig) -> dict[str, str]:
    """task -> sentence: `eval.calvin_env.annotations`, else the CALVIN split's own validation
    sentences, else (with a warning) the play table's held-out ones."""
    from platform.envs.calvin_env import load_val_instructions

    path = cfg.eval.calvin_env.annotations
    official = Path(cfg.data.calvin.path) / "validation" / "lang_annotations" / "embeddings.npy"
    if not path and cfg.data.benchmark == "calvin" and official.is_file():
        path = str(official)  # the split's own rollout sentences, as CALVIN's eval uses
    if path:
        return load_val_instructions(path)
    print("[eval] warning: no eval.calvin_env.annotations; using the play table's held-out "
          "sentences, which are not all CALVIN's", flush=True)
    return playtable_instructions(cfg)


def check(cfg: ExperimentConfig) -> None:
    """calvin_env must be importable and a git checkout (it is installed by hand from one)."""
    from platform.envs.calvin_env import calvin_env_root, require_git_checkout

    try:
        import calvin_env  # noqa: F401
    except ImportError as err:
        raise ConfigError("eval.benchmark calvin_env needs the official calvin_env package "
                          "(README, 'Official CALVIN'); it is not importable") from err
    try:
        require_git_checkout(calvin_env_root(cfg.eval.calvin_env))
    except (ImportError, FileNotFoundError) as err:
        raise ConfigError(f"eval.benchmark calvin_env: {err}") from err


def evaluate(act_fn: ActFn, chunk_shape: tuple[int, int], cfg: ExperimentConfig, use_ray: bool) -> dict:
    """CALVIN chains (official ones by default) on calvin_env workers."""
    from platform.envs.calvin_env import CalvinEnvFactory

    check(cfg)

    seqs = sequence_mode(cfg, "official")
    chains = eval_chains(cfg, seqs)
    return evaluate_chains(act_fn, chunk_shape, cfg, use_ray, chains,
                           CalvinEnvFactory(cfg.eval.calvin_env), instructions(cfg), seqs, "calvin_env")


BENCHMARK = Benchmark(
    name="calvin_env",
    summary="CALVIN chains on the official calvin_env simulator",
    evaluate=evaluate,
    check=check,
    metrics=chain_metrics,
    report=chain_report,
    units=chain_units,
)
