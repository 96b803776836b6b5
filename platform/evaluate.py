"""Evaluate a checkpoint: `python -m platform.evaluate <checkpoint-dir> [--set eval.x=v ...]`.

Runs the CALVIN chain protocol on the play table with a pool of Ray actors (one env each),
batching the policy's inference across them. `--untrained CONFIG` evaluates a freshly
initialised policy of that config instead, as the floor to compare against.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from platform.config import ConfigError, ExperimentConfig, finalize, load_config


class PolicyRunner:
    """Adapts a torch Policy to the protocol's numpy `act_fn` (batched, no grad, EMA weights)."""

    def __init__(self, policy, device: str = "cpu") -> None:
        import torch

        self.torch = torch
        self.policy = policy.to(device).eval()
        self.device = device
        cfg = policy.cfg
        self.chunk_shape = (cfg.action_chunk, cfg.action_dim)

    def __call__(self, obs: dict, instructions: list[str], noise: np.ndarray) -> np.ndarray:
        """(n, T, A) action chunks for n environments."""
        from models.policy import Goal, Observation

        torch = self.torch
        dev = self.device
        with torch.no_grad():
            o = Observation(
                rgb_static=torch.from_numpy(obs["rgb_static"]).to(dev),
                rgb_gripper=torch.from_numpy(obs["rgb_gripper"]).to(dev),
                robot_obs=torch.from_numpy(obs["robot_obs"]).float().to(dev),
            )
            actions = self.policy.predict_actions(
                o, Goal(lang=list(instructions)), noise=torch.from_numpy(noise).to(dev)
            )
        return actions.cpu().numpy()


def run_protocol(policy, cfg: ExperimentConfig, use_ray: bool = True) -> dict:
    """The benchmark's evaluation of `policy` under `cfg.eval`; plain dict of results."""
    from platform.envs.playtable.language import TRAIN_INSTRUCTIONS, VAL_INSTRUCTIONS
    from platform.eval.chains import generate_chains
    from platform.eval.protocol import run_chains
    from platform.eval.workers import WorkerPool

    ev = cfg.eval
    if cfg.data.benchmark != "playtable":
        raise ConfigError(f"evaluation on benchmark {cfg.data.benchmark!r} is not available yet")
    chains = generate_chains(ev.num_chains, ev.chain_length, ev.seed)
    if ev.instructions == "val":
        instruction_for = VAL_INSTRUCTIONS.__getitem__
    else:
        instruction_for = lambda task: TRAIN_INSTRUCTIONS[task][0]  # noqa: E731
    if use_ray:
        from platform.cluster import init_ray

        init_ray()
    n_workers = min(ev.num_workers, ev.num_chains)
    pool = WorkerPool(lambda: (cfg.env,), n_workers, use_ray=use_ray,
                      worker_cpus=ev.worker_cpus, max_restarts=ev.max_worker_restarts)
    runner = PolicyRunner(policy)
    policy.reset()
    try:
        print(f"[eval] {ev.num_chains} chains x {ev.chain_length} on {n_workers} workers", flush=True)
        return run_chains(
            chains, pool, runner, runner.chunk_shape, instruction_for,
            ev.max_steps_per_task, ev.execute_steps, ev.seed,
        )
    finally:
        pool.close()


def evaluate_checkpoint(ckpt: str | Path, cfg: ExperimentConfig | None = None, use_ray: bool = True) -> dict:
    """Evaluate a checkpoint's EMA policy; `cfg` overrides the eval/env sections saved in it."""
    from platform.checkpoint import load_policy

    policy, saved = load_policy(ckpt)
    return evaluate_policy(policy, cfg or saved, use_ray=use_ray)


def evaluate_policy(policy, cfg: ExperimentConfig, use_ray: bool = True) -> dict:
    """Run the protocol, print the metrics; return them with the per-chain `details`."""
    result = run_protocol(policy, cfg, use_ray=use_ray)
    _print_metrics(result["metrics"])
    return {**result["metrics"], "details": result["chains"]}


def _print_metrics(metrics: dict) -> None:
    srs = " ".join(f"{metrics[k]:.2f}" for k in sorted(metrics) if k.startswith("eval/sr_"))
    print(f"[eval] avg_len {metrics['eval/avg_len']:.3f}  success at 1..5: {srs}  "
          f"({metrics['eval/wall_s']:.0f}s, {metrics['eval/env_steps']} steps)", flush=True)
    for k in sorted(metrics):
        if k.startswith("eval/task/"):
            n = metrics[k.replace("eval/task/", "eval/task_n/")]
            print(f"[eval]   {k[len('eval/task/'):]:<22} {metrics[k]:.2f} (n={n})")


def main(argv: list[str] | None = None) -> int:
    """CLI entry point."""
    parser = argparse.ArgumentParser(prog="python -m platform.evaluate", description=__doc__)
    parser.add_argument("checkpoint", nargs="?", help="a checkpoint dir, or a run dir")
    parser.add_argument("--untrained", metavar="CONFIG", help="evaluate a fresh policy of CONFIG")
    parser.add_argument("--benchmark", default="playtable", choices=["playtable"])
    parser.add_argument("--set", dest="overrides", action="append", default=[])
    parser.add_argument("--no-ray", action="store_true", help="run workers in-process")
    parser.add_argument("--out", help="write the results JSON here")
    args = parser.parse_args(argv)
    try:
        if args.untrained:
            import torch

            from models.registry import build_policy

            cfg = finalize(load_config(args.untrained, args.overrides))
            torch.manual_seed(cfg.seed)
            policy = build_policy(cfg.policy, cfg.model)
            result = evaluate_policy(policy, cfg, use_ray=not args.no_ray)
        elif args.checkpoint:
            from platform.checkpoint import resolve_checkpoint_dir
            from platform.config import build_config, override_layers, read_yaml

            ckpt = resolve_checkpoint_dir(args.checkpoint)
            layers = [(str(ckpt / "config.yaml"), read_yaml(ckpt / "config.yaml"))]
            cfg = finalize(build_config(layers + override_layers(args.overrides)))
            result = evaluate_checkpoint(ckpt, cfg, use_ray=not args.no_ray)
        else:
            parser.error("give a checkpoint directory or --untrained CONFIG")
    except (ConfigError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
