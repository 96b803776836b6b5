"""Evaluate a checkpoint: `python -m platform.evaluate <checkpoint-dir> [--set eval.x=v ...]`.

Runs the protocol of the benchmark that evaluates the checkpoint (platform/benchmarks: CALVIN
chains on the play table, or with `--benchmark calvin_env` on the official simulator; LIBERO
suites for data.benchmark libero) with a pool of Ray actors (one env each), batching the
policy's inference across them. `--untrained CONFIG` evaluates a freshly
initialised policy of that config instead, as the floor to compare against. `--videos DIR`
writes the rollout videos of the first `eval.record_chains` chains there (a training run and
a sweep trial write them to `<run dir>/videos/`); without a directory nothing is recorded.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from platform import benchmarks
from platform.config import ConfigError, ExperimentConfig, build_config, load_config


class PolicyRunner:
    """Adapts a torch Policy to the protocol's numpy `act_fn` (batched, no grad, EMA weights)."""

    def __init__(self, policy, device: str = "cpu", batched: bool = False) -> None:
        """`batched`: one inference call for all rows; else one per row, so a row's actions
        do not depend on the other rows (batch size changes float reductions)."""
        import torch

        self.torch = torch
        self.policy = policy.to(device).eval()
        self.device = device
        self.batched = batched
        cfg = policy.cfg
        self.chunk_shape = (cfg.action_chunk, cfg.action_dim)

    def __call__(self, obs: dict, instructions: list[str], noise: np.ndarray) -> np.ndarray:
        """(n, T, A) action chunks for n environments."""
        if self.batched or len(instructions) <= 1:
            return self._predict(obs, instructions, noise)
        return np.concatenate([self._predict({k: v[i : i + 1] for k, v in obs.items()},
                                             instructions[i : i + 1], noise[i : i + 1])
                               for i in range(len(instructions))])

    def _predict(self, obs: dict, instructions: list[str], noise: np.ndarray) -> np.ndarray:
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

    def reset(self, rows: np.ndarray) -> None:
        """New instructions start in `rows` (n,) bool: reset the policy (CALVIN: per subtask).

        The Policy interface's reset() is batch-wide; it forgets caches, so calling it when
        any row starts an instruction is exact for policies whose only state is such caches
        (MDT: none at all), and the protocol always re-predicts those rows from scratch.
        """
        if np.any(rows):
            self.policy.reset()


def run_protocol(policy, cfg: ExperimentConfig, use_ray: bool = True) -> dict:
    """The evaluation protocol of `cfg`'s benchmark run on `policy`: {"metrics", "details"}."""
    import torch

    bench = benchmarks.eval_benchmark(cfg)
    benchmarks.check_eval(cfg)  # e.g. a missing simulator or CLIP path, before any worker is built
    runner = PolicyRunner(policy, batched=cfg.eval.batched_inference)
    policy.reset()
    threads = torch.get_num_threads()
    torch.set_num_threads(cfg.eval.inference_threads)  # the same actions on any machine
    try:
        return bench.evaluate(runner, runner.chunk_shape, cfg, use_ray)
    finally:
        torch.set_num_threads(threads)


def evaluate_checkpoint(ckpt: str | Path, cfg: ExperimentConfig | None = None, use_ray: bool = True,
                        video_dir: str | Path | None = None) -> dict:
    """Evaluate a checkpoint's EMA policy; `cfg` overrides the eval/env sections saved in it
    and the model's eval-time (sampling) fields; any other model change is a ConfigError.
    `video_dir`: where the recorded chains' videos go (None: record none)."""
    from platform.checkpoint import load_policy

    policy, saved = load_policy(ckpt)
    if cfg is not None:
        changed = apply_eval_time_overrides(policy, saved, cfg, source=str(ckpt))
        if changed:
            print("[eval] sampling overrides: " + ", ".join(f"{k}={v!r}" for k, v in changed.items()),
                  flush=True)
    return evaluate_policy(policy, cfg or saved, use_ray=use_ray, video_dir=video_dir)


def eval_time_keys(model_cfg) -> set[str]:
    """Dotted `model.` keys that change only sampling (each config section's EVAL_TIME_FIELDS)."""
    import dataclasses

    keys: set[str] = set()

    def walk(obj, prefix: str) -> None:
        keys.update(prefix + name for name in getattr(type(obj), "EVAL_TIME_FIELDS", ()))
        for f in dataclasses.fields(obj):
            value = getattr(obj, f.name)
            if dataclasses.is_dataclass(value) and not isinstance(value, type):
                walk(value, f"{prefix}{f.name}.")

    walk(model_cfg, "model.")
    return keys


def apply_eval_time_overrides(policy, saved: ExperimentConfig, requested: ExperimentConfig,
                              source: str = "checkpoint") -> dict:
    """Give a loaded policy the requested sampling fields (weights unchanged); return the changes.

    A trained checkpoint's architecture and training fields are fixed: requesting another
    value for any model key outside `eval_time_keys` raises a ConfigError naming it.
    """
    from platform.config import flatten, to_dict

    for key in ("policy", "model_preset"):
        if getattr(requested, key) != getattr(saved, key):
            raise ConfigError(f"{source}: cannot change '{key}' of a trained checkpoint "
                              f"({getattr(saved, key)!r} -> {getattr(requested, key)!r})")
    old = flatten(to_dict(saved.model), "model.")
    new = flatten(to_dict(requested.model), "model.")
    changed = {k: new.get(k) for k in sorted(old.keys() | new.keys()) if old.get(k) != new.get(k)}
    allowed = eval_time_keys(saved.model)
    fixed = [k for k in changed if k not in allowed]
    if fixed:
        k = fixed[0]
        raise ConfigError(
            f"{source}: cannot change '{k}' of a trained checkpoint ({old.get(k)!r} -> {new.get(k)!r}); "
            f"only sampling fields can change at evaluation: {', '.join(sorted(allowed)) or 'none'}"
        )
    if changed:
        policy.cfg = requested.model
    return changed


def evaluate_policy(policy, cfg: ExperimentConfig, use_ray: bool = True,
                    video_dir: str | Path | None = None) -> dict:
    """Run the protocol, print the metrics; return them with the per-rollout `details`.
    With `video_dir`, the recorded chains' videos are written there (`write_videos`);
    without it no chain is recorded."""
    import dataclasses

    if video_dir is None and cfg.eval.record_chains:
        # nobody would see the frames: do not pay for rendering every step of those chains
        cfg = dataclasses.replace(cfg, eval=dataclasses.replace(cfg.eval, record_chains=0))
    result = run_protocol(policy, cfg, use_ray=use_ray)
    bench = benchmarks.eval_benchmark(cfg)
    for line in bench.report(result) if bench.report is not None else []:
        print(line, flush=True)
    if video_dir is not None:
        paths = write_videos(result.get("videos", []), Path(video_dir), cfg.eval.video_format)
        if paths:
            print(f"[eval] {len(paths)} rollout videos -> {Path(video_dir)}", flush=True)
    return {**result["metrics"], "details": result["details"]}


def write_videos(videos: list[dict], video_dir: Path, fmt: str = "auto", fps: int = 15) -> list[Path]:
    """Write each recorded chain (platform/eval/protocol.py: chain_video) as
    `video_dir/chain_<index>.<mp4|gif>`, captioned; earlier chain videos there are removed
    first, so the folder holds this evaluation's only. Returns the paths written."""
    from platform.video import Segment, captioned_frames, write_video

    if video_dir.is_dir():
        for old in video_dir.glob("chain_*"):
            if old.suffix in (".mp4", ".gif"):
                old.unlink()
    paths = []
    for video in sorted(videos, key=lambda v: v["chain"]):
        if not len(video["frames"]):
            continue  # a chain that executed no step has nothing to show
        segments = [Segment(text, steps, ok) for text, ok, steps in video["segments"]]
        frames = captioned_frames(video["frames"], segments, hold=fps // 2)
        paths.append(write_video(video_dir / f"chain_{video['chain']:03d}", frames, fmt, fps))
    return paths


def main(argv: list[str] | None = None) -> int:
    """CLI entry point."""
    parser = argparse.ArgumentParser(prog="python -m platform.evaluate", description=__doc__)
    parser.add_argument("checkpoint", nargs="?", help="a checkpoint dir, or a run dir")
    parser.add_argument("--untrained", metavar="CONFIG", help="evaluate a fresh policy of CONFIG")
    parser.add_argument("--benchmark", default=None, metavar="NAME",
                        help="the registered benchmark whose protocol evaluates (eval.benchmark), "
                             "e.g. calvin_env for CALVIN chains on the official simulator")
    parser.add_argument("--set", dest="overrides", action="append", default=[])
    parser.add_argument("--no-ray", action="store_true", help="run workers in-process")
    parser.add_argument("--out", help="write the results JSON here")
    parser.add_argument("--videos", metavar="DIR", default=None,
                        help="write the first eval.record_chains chains' rollout videos here")
    args = parser.parse_args(argv)
    from platform.checkpoint import CheckpointError
    from platform.data.errors import DatasetError

    if args.benchmark:
        args.overrides.insert(0, f"eval.benchmark={args.benchmark}")
    try:
        if args.untrained:
            import torch

            from models.registry import build_policy

            cfg = benchmarks.finalize(load_config(args.untrained, args.overrides))
            torch.manual_seed(cfg.seed)
            policy = build_policy(cfg.policy, cfg.model)
            result = evaluate_policy(policy, cfg, use_ray=not args.no_ray, video_dir=args.videos)
        elif args.checkpoint:
            from platform.checkpoint import checkpoint_layers, resolve_checkpoint_dir

            ckpt = resolve_checkpoint_dir(args.checkpoint)
            cfg = benchmarks.finalize(build_config(checkpoint_layers(ckpt, args.overrides)))
            result = evaluate_checkpoint(ckpt, cfg, use_ray=not args.no_ray, video_dir=args.videos)
        else:
            parser.error("give a checkpoint directory or --untrained CONFIG")
    except (ConfigError, FileNotFoundError, CheckpointError, DatasetError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
