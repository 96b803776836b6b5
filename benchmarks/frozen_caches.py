"""Frozen-encoder caches: build time and disk size per 1,000 frames, agreement with on-the-fly
encoding, and the data target (reader samples/s with the caches on against the samples/s the
fast training step consumes), all measured in this process.

    python -m benchmarks.frozen_caches [--frames 200] [--threads N] [--batch 8] [--skip-mdtv]
                                       [--clip-vision DIR --clip-text DIR]

Writes a synthetic split in the official CALVIN layout at the paper's sizes (224 px static,
84 px gripper; tests/fixtures/calvin_official.py) in a temp dir, converts it to the frame
cache, then builds each cache the way `platform.train` does (platform/frozen.py):
- paper_clip: frozen CLIP ViT-B/16 embeddings of every static frame (goal images), 512 fp16;
- MDT-V paper: the frozen ViT-S/16 token encoder's 196 x 384 fp16 tokens per frame and camera
  (goals and, with token_encoder.obs_cache=auto, observations).
Without local weights the encoders are random full-size models (benchmarks/random_clip.py;
cost and size do not depend on the weights). Build times scale linearly with the frame count,
so "s per 1,000 frames" is the measured rate; run with more --frames to check.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from benchmarks.mdt_speed import load_average, make_batch, paired_medians
from benchmarks.perf_targets import build, configs, train_step, with_goal_embeddings
from models.mdt.mdtv import MDTVPolicy
from models.mdt.mdtv import paper_config as mdtv_paper
from models.policy import PlayBatch
from platform.config.calvin import CalvinDataConfig
from platform.data import keys as K
from platform.data.batching import PlayBatchSampler
from platform.data.calvin import CalvinDataset
from platform.frozen import build_frozen_caches
from tests.fixtures.calvin_official import write_official_calvin_split

TARGET_DATA = 5.0


def _split(root: Path, frames: int) -> CalvinDataset:
    """A synthetic CALVIN split of `frames` frames at 224 / 84 px, read through the frame cache."""
    if frames < 64:
        raise SystemExit("--frames must be >= 64 (the fixture's language windows are 64 frames)")
    n_seg = max(1, frames // 100)  # segments of 100+ frames
    seg = [frames // n_seg] * (n_seg - 1) + [frames - (frames // n_seg) * (n_seg - 1)]
    write_official_calvin_split(root, segment_lengths=seg, image_size=224, gripper_size=84, tactile_size=(16, 12),
                                n_lang=max(4, frames // 50), validation=False)
    return CalvinDataset(CalvinDataConfig(path=str(root), cache_progress_every=10**9))


def _report(name: str, policy, ds: CalvinDataset) -> tuple:
    """Build the policy's caches over `ds` (fresh), print time, size and agreement; return tables."""
    t0 = time.perf_counter()
    goal, obs = build_frozen_caches(policy, ds, batch_size=16, log=lambda _: None)
    dt = time.perf_counter() - t0
    n = len(ds.frame_ids)
    tables = ([("goal", goal)] if goal is not None else []) + sorted(obs.items())
    seen, disk = set(), 0
    for _, t in tables:
        if t.cache_dir not in seen:
            seen.add(t.cache_dir)
            disk += t.disk_bytes()
    per_frame_mb = disk / n / 1e6
    print(f"{name}: {len(seen)} cache(s), {n} frames built in {dt:.1f} s -> {dt / n * 1000:.0f} s per 1,000 frames "
          f"({n / dt:.1f} frames/s), {per_frame_mb * 1000:.1f} MB per 1,000 frames on disk")
    rng = np.random.default_rng(0)
    ids = np.sort(rng.choice(ds.frame_ids, size=min(8, n), replace=False))
    policy.eval()
    for key, t in tables:
        cam = "rgb_static" if key in ("goal", "rgb_static") else "rgb_gripper"
        emb = next(e for e in policy.frozen_embedders() if e.camera == cam)
        with torch.no_grad():
            live = emb.embed(torch.from_numpy(ds.read_frames(cam, ids))).float().numpy()
        err = np.abs(t.gather(ids).astype(np.float32) - live).max() / max(np.abs(live).max(), 1e-12)
        print(f"  {key:<11} {tuple(t.array.shape[1:])} fp16: max |cached - on the fly| / max |on the fly| = {err:.1e}")
    return goal, obs


def _reader_rate(sampler: PlayBatchSampler, steps: int) -> float:
    """Samples/s of sampler.batch (with whatever caches it carries), after one warm-up batch."""
    sampler.batch(10**6)
    t0 = time.perf_counter()
    for s in range(steps):
        b = sampler.batch(s)
        _ = [torch.from_numpy(np.ascontiguousarray(b[p][k])) for p in ("vis", "lang") if b[p] is not None
             for k in (K.RGB_STATIC, K.RGB_GRIPPER, K.GOAL_EMBEDDING, K.FUTURE_RGB_STATIC) if k in b[p]]
    return steps * (sampler.batch_vis + sampler.batch_lang) / (time.perf_counter() - t0)


def main() -> None:
    """Parse arguments; print each cache's costs, then the data target's ratio."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--batch", type=int, default=8, help="training windows per dataset (vis and lang)")
    ap.add_argument("--skip-mdtv", action="store_true")
    ap.add_argument("--clip-vision", default="")
    ap.add_argument("--clip-text", default="")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device("cpu")
    vision, text = args.clip_vision, args.clip_text
    if not (vision and text):
        from benchmarks.random_clip import random_clip_dirs

        vision, text = random_clip_dirs()
    print(f"== frozen-encoder caches on cpu, {torch.get_num_threads()} threads, {args.frames} frames ==")
    print(f"load average before: {load_average()}")
    cfgs = configs(vision, text, "off", device)
    with tempfile.TemporaryDirectory() as tmp:
        ds = _split(Path(tmp), args.frames)
        fast_pol = build(cfgs["fast"], device)
        goal, _ = _report("paper_clip CLIP goal cache", fast_pol, ds)
        if not args.skip_mdtv:
            cfg = mdtv_paper()
            cfg = dataclasses.replace(cfg, token_encoder=dataclasses.replace(cfg.token_encoder, obs_cache="auto"))
            torch.manual_seed(0)
            _report("MDT-V paper token caches (goal + both cameras)", MDTVPolicy(cfg), ds)
        # the data target: the reader with the goal cache on, against the fast step's consumption
        from platform.data.frozen_cache import EmbeddedDataset

        b = args.batch
        sampler = PlayBatchSampler(EmbeddedDataset(ds, goal, {}), b, b, seed=0)
        reads = [_reader_rate(sampler, 30) for _ in range(3)]
        batch = PlayBatch(vis=make_batch(cfgs["fast"], b, device, False), lang=make_batch(cfgs["fast"], b, device, True))
        step = train_step(fast_pol, with_goal_embeddings(fast_pol, batch), fused=True, autocast=False)
        t_step, _ = paired_medians(step, lambda: None, device, 1, 3)
        read, train = statistics.median(reads), 2 * b / t_step
        ratio = read / train
        print(f"data B={b}+{b}: reader with the goal cache {read:8.0f} samples/s (1 process, no workers) | "
              f"fast training step consumes {train:6.2f} samples/s")
        print(f"  -> reader / training x{ratio:.0f} (target >= {TARGET_DATA:.0f}x: "
              f"{'met' if ratio >= TARGET_DATA else 'NOT met'})")
        print(f"load average after: {load_average()}")


if __name__ == "__main__":
    main()
