"""GPU check: every policy preset trains and samples in fp32 and bf16, the fast path agrees with
the plain path, and train samples/s and B=1 latency are printed beside the plain path.

    python -m benchmarks.gpu_check              # on a CUDA machine; under 5 minutes on one GPU
    python -m benchmarks.gpu_check --dry-run    # the same checks on the CPU, smoke presets only

torch and `models/` only (GPU machines have no Ray, MLflow or Lightning); `transformers` is
optional: without it the paper_clip preset is skipped (it needs CLIP; random full-size towers
from benchmarks/random_clip.py otherwise). Without a GPU and without --dry-run it prints
"no GPU: skipped" and exits 0.

Per preset (mdt paper / paper_clip / smoke, mdtv paper / smoke, mt_act and distill_d paper /
smoke): `--steps` AdamW steps on a random batch of B + B windows in fp32 and under bf16
autocast (losses finite; the first step's bf16 loss within LOSS_RTOL of fp32), then a chunk at
B=4 from fixed noise. MDT and MDT-V: the fast path (precomputed decoder work, CUDA graphs) in
fp32 matches the plain path within FAST_ATOL, bf16 within BF16_ATOL (mean |difference|) of fp32.
Timing (MDT paper_clip, or paper without transformers; smoke in a dry run): training at B=128+128 fast (bf16
autocast, cached goal embeddings, fused AdamW) against plain (fp32, CLIP every step, default
AdamW), and B=1 latency fast (bf16, CUDA graph) against plain (fp32, eager, no precompute).
Exits 1 if any check fails.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time

import torch

from benchmarks.mdt_speed import INSTR, make_batch, make_obs, paired_medians
from models.config import FastPathConfig
from models.policy import Goal, PlayBatch
from models.registry import REGISTRY

FAST_ATOL = 1e-4  # fp32 fast path vs plain path, max |action difference|
BF16_ATOL = 5e-2  # bf16 vs fp32 actions, mean |difference| (actions lie in [-1, 1])
LOSS_RTOL = 5e-2  # bf16 vs fp32 first training loss, relative


def has_transformers() -> bool:
    """Whether the optional CLIP dependency is installed."""
    try:
        import transformers  # noqa: F401
    except ImportError:
        return False
    return True


def preset_config(policy: str, preset: str):
    """The preset's config; paper_clip gets random full-size CLIP directories."""
    cfg = REGISTRY[policy].presets[preset]()
    if preset == "paper_clip":
        from benchmarks.random_clip import random_clip_dirs

        vision, text = random_clip_dirs()
        cfg.encoder = dataclasses.replace(cfg.encoder, clip_vision_path=vision, clip_text_path=text)
    return cfg


def with_fast(cfg, **fields):
    """cfg with its fast section replaced (MDT and MDT-V), unchanged for the other policies."""
    if not hasattr(cfg, "fast"):
        return cfg
    return dataclasses.replace(cfg, fast=FastPathConfig(**fields))


def train_losses(policy: str, cfg, device: torch.device, b: int, steps: int, bf16: bool) -> list[float]:
    """Losses of `steps` fused-AdamW steps from seed-0 weights on one random batch."""
    torch.manual_seed(0)
    pol = REGISTRY[policy].policy_cls(cfg).to(device).train()
    torch.manual_seed(1)
    batch = PlayBatch(vis=make_batch(cfg, b, device, False), lang=make_batch(cfg, b, device, True))
    opt = torch.optim.AdamW([p for p in pol.parameters() if p.requires_grad], lr=1e-4, fused=True)
    out = []
    for step in range(steps):
        torch.manual_seed(100 + step)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
            loss, _ = pol.compute_loss(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        out.append(float(loss.detach()))
    return out


def chunk(policy: str, cfg, device: torch.device, bf16: bool, b: int = 4) -> torch.Tensor:
    """One action chunk of seed-0 weights from fixed noise and a language goal."""
    torch.manual_seed(0)
    pol = REGISTRY[policy].policy_cls(cfg).to(device).eval()
    obs = make_obs(cfg, b, device)
    noise = torch.randn(b, cfg.action_chunk, cfg.action_dim, generator=torch.Generator().manual_seed(3)).to(device)
    goal = Goal(lang=[INSTR[i % len(INSTR)] for i in range(b)])
    autocast = bf16 and not hasattr(cfg, "fast")  # MDT's own switch is fast.inference_dtype
    with torch.autocast(device.type, dtype=torch.bfloat16, enabled=autocast):
        return pol.predict_actions(obs, goal, noise).float()


def check_preset(policy: str, preset: str, device: torch.device, b: int, steps: int) -> list[str]:
    """Run one preset's checks; print a line; return its failures."""
    t0 = time.time()
    cfg = preset_config(policy, preset)
    plain = with_fast(cfg, precompute=False)
    fails = []
    fp32 = train_losses(policy, plain, device, b, steps, bf16=False)
    bf16 = train_losses(policy, plain, device, b, steps, bf16=True)
    finite = all(map(torch.isfinite, map(torch.tensor, fp32 + bf16)))
    rel = abs(bf16[0] - fp32[0]) / max(abs(fp32[0]), 1e-8)
    if not finite:
        fails.append(f"{policy}/{preset}: non-finite loss {fp32} {bf16}")
    if rel > LOSS_RTOL:
        fails.append(f"{policy}/{preset}: bf16 loss {bf16[0]:.4f} vs fp32 {fp32[0]:.4f} (rel {rel:.3f} > {LOSS_RTOL})")
    a_plain = chunk(policy, plain, device, bf16=False)
    gpu = device.type == "cuda"
    a_fast = chunk(policy, with_fast(cfg, precompute=True, cuda_graphs=gpu), device, bf16=False)
    a_bf16 = chunk(policy, with_fast(cfg, precompute=True, cuda_graphs=gpu, inference_dtype="bfloat16"), device,
                   bf16=True)
    d_fast = float((a_fast - a_plain).abs().max())
    d_bf16 = float((a_bf16 - a_plain).abs().mean())
    if d_fast > FAST_ATOL:
        fails.append(f"{policy}/{preset}: fast path differs from plain by {d_fast:.2e} > {FAST_ATOL}")
    if d_bf16 > BF16_ATOL or not torch.isfinite(a_bf16).all():
        fails.append(f"{policy}/{preset}: bf16 actions differ from fp32 by {d_bf16:.2e} (mean) > {BF16_ATOL}")
    print(f"{policy:>9}/{preset:<10} loss fp32 {fp32[0]:.4f}->{fp32[-1]:.4f} bf16 {bf16[0]:.4f}->{bf16[-1]:.4f} "
          f"| actions: fast-plain max {d_fast:.1e}, bf16-fp32 mean {d_bf16:.1e} | {time.time() - t0:.1f} s "
          f"{'ok' if not fails else 'FAILED'}", flush=True)
    return fails


def timing(device: torch.device, b: int, name: str) -> None:
    """Train samples/s and B=1 latency, fast against plain, for MDT preset `name`."""
    from benchmarks.perf_targets import predict, train_step, with_goal_embeddings
    from models.mdt.policy import MDTPolicy

    cfg = preset_config("mdt", name)
    gpu = device.type == "cuda"
    plain_cfg = dataclasses.replace(with_fast(cfg, precompute=False),
                                    encoder=dataclasses.replace(cfg.encoder, goal_cache="off"))
    fast_cfg = with_fast(cfg, precompute=True, cuda_graphs=gpu, inference_dtype="bfloat16" if gpu else "float32")
    torch.manual_seed(0)
    fast_pol, plain_pol = MDTPolicy(fast_cfg).to(device), MDTPolicy(plain_cfg).to(device)
    batch = PlayBatch(vis=make_batch(cfg, b, device, False), lang=make_batch(cfg, b, device, True))
    fast_batch = with_goal_embeddings(fast_pol, batch) if fast_pol.frozen_embedders() else batch
    t_fast, t_plain = paired_medians(train_step(fast_pol, fast_batch, fused=True, autocast=gpu),
                                     train_step(plain_pol, batch, fused=False, autocast=False), device, 2, 5)
    print(f"mdt/{name} train B={b}+{b}: fast {2 * b / t_fast:8.1f} samples/s | plain {2 * b / t_plain:8.1f} "
          f"samples/s | x{t_plain / t_fast:.2f}")
    l_fast, l_plain = paired_medians(predict(fast_pol, 1, device), predict(plain_pol, 1, device), device, 3, 15)
    where = torch.cuda.get_device_name(device) if gpu else "cpu"
    print(f"mdt/{name} latency B=1: fast {l_fast * 1e3:7.2f} ms | plain {l_plain * 1e3:7.2f} ms | "
          f"x{l_plain / l_fast:.2f} on {where}" + (f" (target < 10 ms: {'met' if l_fast < 0.01 else 'NOT met'})"
                                                  if gpu else ""))


def main() -> int:
    """Run every preset's checks and the timing; 0 when everything passed (or no GPU)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dry-run", action="store_true", help="run on the CPU: smoke presets, tiny batches")
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--batch", type=int, default=None, help="check batch per dataset (GPU 8, dry run 2)")
    ap.add_argument("--timing-batch", type=int, default=None, help="timed training batch (GPU 128)")
    ap.add_argument("--no-timing", action="store_true")
    args = ap.parse_args()
    if not torch.cuda.is_available() and not args.dry_run:
        print("no GPU: skipped (python -m benchmarks.gpu_check --dry-run runs the checks on the CPU)")
        return 0
    device = torch.device("cuda" if torch.cuda.is_available() and not args.dry_run else "cpu")
    t0 = time.time()
    where = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu (dry run)"
    print(f"== gpu_check on {where}, torch {torch.__version__} ==")
    presets = [(p, s) for p in REGISTRY for s in REGISTRY[p].presets
               if (not args.dry_run or s == "smoke") and (s != "paper_clip" or has_transformers())]
    if not has_transformers():
        print("transformers not installed: mdt/paper_clip skipped")
    b = args.batch or (2 if args.dry_run else 8)
    fails = []
    for policy, preset in presets:
        fails += check_preset(policy, preset, device, b, args.steps)
    if not args.no_timing:
        name = "smoke" if args.dry_run else ("paper_clip" if has_transformers() else "paper")
        timing(device, args.timing_batch or (4 if args.dry_run else 128), name)
    print(f"{len(presets)} presets, {len(fails)} failures, {time.time() - t0:.0f} s")
    for f in fails:
        print("FAILED:", f)
    return 1 if fails else 0


if __name__ == "__main__":
    sys.exit(main())
