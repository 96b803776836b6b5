"""MDT speed: training samples/s and action-chunk latency, each against an in-process baseline.

python -m benchmarks.mdt_speed [--preset smoke|paper|both] [--quick] [--device cpu|cuda]

Training: fwd + bwd + AdamW on a PlayBatch of B vis + B lang windows (all losses on); baseline
is fuse_batches=False (vis, lang and CLA passes run separately, as the authors' training_step).
Latency: predict_actions (10 DDIM steps) at B=1 and B=8 with a language goal; baseline is
cache_encoder=False (transformer encoder re-run at every denoising step, as the authors' code).
Both baselines change one thing each; the targets of the fast path against everything the
authors' code does per step, frozen CLIP included, are benchmarks/perf_targets.py's.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time
from collections.abc import Callable

import torch

from models.mdt.config import PRESETS, MDTConfig
from models.mdt.policy import MDTPolicy
from models.policy import Goal, Observation, PlayBatch, TrainBatch

INSTR = ["open the drawer", "push the red block left", "turn on the lamp", "lift the pink block"]


def load_average() -> str:
    """The 1, 5 and 15 minute load averages: how busy a shared machine was while timing."""
    import os

    try:
        return " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "unknown"


def _sync(device: torch.device) -> None:
    """Wait for queued GPU work so timings are real."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def paired_medians(
    fa: Callable[[], object], fb: Callable[[], object], device: torch.device, warmup: int, reps: int
) -> tuple[float, float]:
    """Median wall-clock seconds of fa and fb, timed alternately so that load from other
    processes on a shared machine hits both alike."""
    for _ in range(warmup):
        fa()
        fb()
    ta, tb = [], []
    for _ in range(reps):
        for fn, out in ((fa, ta), (fb, tb)):
            _sync(device)
            t = time.perf_counter()
            fn()
            _sync(device)
            out.append(time.perf_counter() - t)
    return statistics.median(ta), statistics.median(tb)


def make_obs(cfg: MDTConfig, b: int, device: torch.device) -> Observation:
    """Random uint8 camera images and robot state of the configured sizes."""
    s, g = cfg.image_size_static, cfg.image_size_gripper
    return Observation(
        rgb_static=torch.randint(0, 256, (b, s, s, 3), dtype=torch.uint8, device=device),
        rgb_gripper=torch.randint(0, 256, (b, g, g, 3), dtype=torch.uint8, device=device),
        robot_obs=torch.randn(b, 15, device=device),
    )


def make_batch(cfg: MDTConfig, b: int, device: torch.device, lang: bool) -> TrainBatch:
    """A random training batch of b windows."""
    obs = make_obs(cfg, b, device)
    return TrainBatch(
        obs=obs,
        actions=torch.rand(b, cfg.action_chunk, cfg.action_dim, device=device) * 2 - 1,
        goal_rgb_static=obs.rgb_static.flip(1).contiguous(),
        future_rgb_static=obs.rgb_static.flip(2).contiguous(),
        future_rgb_gripper=obs.rgb_gripper,
        lang=[INSTR[i % len(INSTR)] for i in range(b)] if lang else None,
    )


def train_step_fn(cfg: MDTConfig, b: int, device: torch.device) -> Callable[[], None]:
    """A closure running one fwd + bwd + AdamW step of a fresh policy on b + b windows."""
    torch.manual_seed(0)
    pol = MDTPolicy(cfg).to(device).train()
    opt = torch.optim.AdamW(pol.parameters(), lr=1e-4, betas=(0.9, 0.9), weight_decay=0.05)
    batch = PlayBatch(vis=make_batch(cfg, b, device, False), lang=make_batch(cfg, b, device, True))

    def step() -> None:
        loss, _ = pol.compute_loss(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    return step


def predict_fn(cfg: MDTConfig, b: int, device: torch.device) -> Callable[[], None]:
    """A closure predicting one action chunk for b samples with a language goal."""
    torch.manual_seed(0)
    pol = MDTPolicy(cfg).to(device).eval()
    obs, goal = make_obs(cfg, b, device), Goal(lang=[INSTR[i % len(INSTR)] for i in range(b)])
    return lambda: pol.predict_actions(obs, goal)


def run_preset(name: str, device: torch.device, quick: bool, train_batch: int | None) -> None:
    """Print training throughput and latency of one preset, each with its baseline ratio."""
    cfg = PRESETS[name]()
    if train_batch is None:
        # realistic per-dataset batch: authors' 128 on a GPU; what fits a CPU step in seconds
        train_batch = 128 if device.type == "cuda" else (32 if name == "smoke" else 8)
        if quick:
            train_batch = min(train_batch, 8 if name == "paper" else 16)
    w, r = (1, 5) if quick else (2, 11)
    print(f"== {name} on {device} (threads {torch.get_num_threads()}) ==")
    fast_s, slow_s = paired_medians(
        train_step_fn(cfg, train_batch, device),
        train_step_fn(dataclasses.replace(cfg, fuse_batches=False), train_batch, device), device, w, r,
    )
    fast, slow = 2 * train_batch / fast_s, 2 * train_batch / slow_s
    print(f"train  B={train_batch}+{train_batch}: {fast:8.1f} samples/s, {fast_s:.3f} s/step  "
          f"(baseline per-part passes {slow:8.1f} samples/s, speed-up x{fast / slow:.2f})")
    for b in (1, 8):
        cached, uncached = paired_medians(
            predict_fn(cfg, b, device), predict_fn(dataclasses.replace(cfg, cache_encoder=False), b, device),
            device, w, r,
        )
        print(f"latency B={b}: {cached * 1e3:8.1f} ms/chunk  "
              f"(baseline encoder every step {uncached * 1e3:8.1f} ms, speed-up x{uncached / cached:.2f})")


def main() -> None:
    """Parse arguments and run the requested presets."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", choices=["smoke", "paper", "both"], default="both")
    ap.add_argument("--quick", action="store_true", help="fewer repetitions, smaller batches")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--batch", type=int, default=None, help="training windows per dataset")
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (CPU)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    for name in (["smoke", "paper"] if args.preset == "both" else [args.preset]):
        run_preset(name, device, args.quick, args.batch)


if __name__ == "__main__":
    main()
