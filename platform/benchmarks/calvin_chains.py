"""CALVIN's chain evaluation as the play table and calvin_env entries share it: chains of
`eval.sequences`, a pool of workers around an env factory, the metric names and their print."""

from __future__ import annotations

from typing import Any

from platform.benchmarks.base import Metrics
from platform.config import ConfigError, ExperimentConfig
from platform.eval.scheduler import ActFn
from platform.paths import resolve_path


def chain_metrics(cfg: ExperimentConfig) -> Metrics:
    """avg_len first, then the success rate at each chain position."""
    return Metrics("eval/avg_len",
                   ("eval/avg_len", *(f"eval/sr_{i}" for i in range(1, cfg.eval.chain_length + 1))),
                   counts=("eval/avg_len",))


def sequence_mode(cfg: ExperimentConfig, default: str) -> str:
    """`eval.sequences` with `auto` resolved to the simulator's default."""
    return default if cfg.eval.sequences == "auto" else cfg.eval.sequences


def eval_chains(cfg: ExperimentConfig, sequences: str) -> list:
    """The evaluation chains of `cfg` in sequence mode `sequences` (official ones cached): those
    with index in [eval.first_chain, eval.first_chain + eval.num_chains), keeping their index.

    Play-table chain i depends on (eval.seed, i) only, so a range is exactly those chains of a
    full run; CALVIN's official list depends on its length (get_sequences shuffles all of it),
    so there a range is a slice of the first `first_chain + num_chains` official sequences."""
    from platform.eval.chains import make_chains

    ev = cfg.eval
    chains = make_chains(sequences, ev.first_chain + ev.num_chains, ev.chain_length, ev.seed,
                         cache_dir=resolve_path(cfg.data.root) / ".eval_sequences",
                         task_set=cfg.env.task_set)
    return chains[ev.first_chain:]


def evaluate_chains(act_fn: ActFn, chunk_shape: tuple[int, int], cfg: ExperimentConfig,
                    use_ray: bool, chains: list, factory: Any, sentences: dict[str, str],
                    sequences: str, simulator: str) -> dict:
    """Run `chains` on workers built by `factory`; plain results {"metrics", "details",
    "videos"} (the first `eval.record_chains` chains' frames, platform/eval/protocol.py)."""
    from platform.eval.multi_env import make_pool
    from platform.eval.protocol import run_chains

    ev = cfg.eval
    missing = sorted({t for c in chains for t in c.tasks} - set(sentences))
    if missing:
        raise ConfigError(f"no {ev.instructions} instruction for task(s) {missing}"
                          + ("; set eval.calvin_env.annotations" if simulator == "calvin_env" else ""))
    if use_ray:
        from platform.cluster import init_ray

        init_ray()
    k = max(1, min(ev.envs_per_worker, -(-ev.num_chains // ev.num_workers)))  # no idle envs
    n_workers = min(ev.num_workers, -(-ev.num_chains // k))
    pool = make_pool(lambda: (factory,), n_workers, k, use_ray=use_ray,
                     worker_cpus=ev.worker_cpus, max_restarts=ev.max_worker_restarts,
                     worker_threads=ev.worker_threads, groups=ev.pipeline_groups)
    try:
        envs = f" x {k} envs" if k > 1 else ""
        print(f"[eval] {len(chains)} {sequences} chains x {ev.chain_length} on {n_workers}{envs} {simulator} "
              f"workers, {ev.max_steps_per_task} steps per instruction", flush=True)
        out = run_chains(chains, pool, act_fn, chunk_shape, sentences.__getitem__,
                         ev.max_steps_per_task, ev.execute_steps, ev.seed,
                         record_chains=ev.record_chains)
    finally:
        pool.close()
    return {"metrics": out["metrics"], "details": out["chains"], "videos": out["videos"]}


def chain_units(details: list[dict]) -> dict[str, list[float]]:
    """Per chain: its length (avg_len) and whether it reached position i (sr_i); per task
    attempt: whether it succeeded (eval/task/<task>)."""
    length = max((len(d["tasks"]) for d in details), default=0)
    units: dict[str, list[float]] = {"eval/avg_len": [float(d["successes"]) for d in details]}
    for i in range(1, length + 1):
        units[f"eval/sr_{i}"] = [float(d["successes"] >= i) for d in details]
    for d in details:
        for task, ok, _ in d["log"]:
            units.setdefault(f"eval/task/{task}", []).append(float(ok))
    return units


def chain_report(result: dict) -> list[str]:
    """The printed summary of a chain evaluation: avg_len, success per position, per task."""
    metrics = result["metrics"]
    srs = " ".join(f"{metrics[k]:.2f}" for k in sorted(metrics) if k.startswith("eval/sr_"))
    lines = [f"[eval] avg_len {metrics['eval/avg_len']:.3f}  success at 1..5: {srs}  "
             f"({metrics['eval/wall_s']:.0f}s, {metrics['eval/env_steps']} steps)"]
    for k in sorted(metrics):
        if k.startswith("eval/task/"):
            n = metrics[k.replace("eval/task/", "eval/task_n/")]
            lines.append(f"[eval]   {k[len('eval/task/'):]:<22} {metrics[k]:.2f} (n={n})")
    return lines
