"""LeRobot datasets (v3.0, v2.1) as training data, evaluated open loop on the dataset itself.

A LeRobot dataset has no simulator, so its protocol scores predicted action chunks against the
recorded ones (docs/lerobot.md, "Offline evaluation"): `python -m platform.train
configs/lerobot_example.yaml` trains and then reports `eval/action_mse` with no simulator;
`eval.benchmark: <another>` evaluates on that benchmark's protocol instead (when the dataset
was recorded there), and `--no-eval` skips evaluation.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from platform.benchmarks.base import Benchmark, Metrics, with_model_window
from platform.config import ConfigError, ExperimentConfig
from platform.eval.scheduler import ActFn
from platform.paths import resolve_path

EVAL_BATCH = 32  # windows per policy call


def finalize(cfg: ExperimentConfig) -> ExperimentConfig:
    """Path required; chunk, foresight, proprio and action sizes from the model, and with
    `resize` the cached frame sizes too."""
    lr = cfg.data.lerobot
    if not lr.path:
        raise ConfigError("config: data.lerobot.path must name a LeRobot dataset root (the folder "
                          "holding meta/info.json) for benchmark 'lerobot'")
    m = cfg.model
    sizes = ({"image_size_static": m.image_size_static, "image_size_gripper": m.image_size_gripper}
             if lr.resize else {})
    lr = dataclasses.replace(lr, path=str(resolve_path(lr.path)), state_dim=m.proprio_dim,
                             action_dim=m.action_dim, **sizes)
    lr = with_model_window(lr, cfg)
    return dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, lerobot=lr))


def dataset(cfg: ExperimentConfig):
    """The training episodes' windows (camera frames decoded once into a memory-mapped cache)."""
    from platform.data.lerobot import LeRobotDataset

    return LeRobotDataset(cfg.data.lerobot)


def evaluate(act_fn: ActFn, chunk_shape: tuple[int, int], cfg: ExperimentConfig, use_ray: bool) -> dict:
    """Open-loop action error on `eval_windows` windows of the held-out (or training) episodes,
    each conditioned on its task string, in the dataset's units (the policy un-normalises its
    predictions); no simulator, so `use_ray` is not needed."""
    from platform.data import keys as K
    from platform.data.lerobot import LeRobotDataset

    t0 = time.time()
    lr = cfg.data.lerobot
    ds = LeRobotDataset(lr, split="eval")
    if ds.len_vis == 0:
        raise ConfigError(f"config: no episode of {lr.path} has a window of {lr.action_chunk} frames to evaluate")
    rng = np.random.default_rng([cfg.eval.seed, 11])
    starts = ds.vis_start(np.sort(rng.choice(ds.len_vis, size=min(lr.eval_windows, ds.len_vis), replace=False)))
    T, A = chunk_shape
    used = ds.action_used  # the padded action entries are not scored
    details = []
    for lo in range(0, len(starts), EVAL_BATCH):
        t = starts[lo : lo + EVAL_BATCH]
        b = ds.sample_batch(t, rng)
        obs = {k: np.ascontiguousarray(b[k]) for k in (K.RGB_STATIC, K.RGB_GRIPPER, K.ROBOT_OBS)}
        tasks = ds.instruction_at(t)
        if hasattr(act_fn, "reset"):
            act_fn.reset(np.ones(len(t), dtype=bool))
        pred = np.asarray(act_fn(obs, tasks, rng.standard_normal((len(t), T, A)).astype(np.float32)))
        err = pred[..., :used] - b[K.ACTIONS][..., :used]
        episodes = [ds.episodes[r] for r in ds.episode_of(t)]
        for i in range(len(t)):
            details.append({"frame_id": int(t[i]), "episode": int(episodes[i]), "task": tasks[i],
                            "mse": float(np.mean(err[i] ** 2)), "mae": float(np.mean(np.abs(err[i])))})
    metrics = {"eval/action_mse": float(np.mean([d["mse"] for d in details])),
               "eval/action_mae": float(np.mean([d["mae"] for d in details])),
               "eval/num_windows": len(details), "eval/wall_s": time.time() - t0}
    split = "held-out" if lr.holdout_episodes else "training"
    return {"metrics": metrics, "details": details, "split": split}


def metrics(cfg: ExperimentConfig) -> Metrics:
    """Mean squared action error over the chunk (lower is better)."""
    return Metrics("eval/action_mse", ("eval/action_mse", "eval/action_mae"), mode="min", per_task="")


def report(result: dict) -> list[str]:
    """Action errors and where they were measured."""
    m = result["metrics"]
    return [f"[eval] lerobot open loop on {m['eval/num_windows']} windows of the {result['split']} episodes: "
            f"action mse {m['eval/action_mse']:.4f}, mae {m['eval/action_mae']:.4f} in the dataset's units "
            f"({m['eval/wall_s']:.0f}s)"]


BENCHMARK = Benchmark(
    name="lerobot",
    summary="a local LeRobot-format dataset (v3.0 or v2.1), evaluated open loop on its own episodes",
    dataset=dataset,
    finalize=finalize,
    evaluate=evaluate,
    metrics=metrics,
    report=report,
)
