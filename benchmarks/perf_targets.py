"""The performance targets' ratios, fast path against the naive path, measured in this process.

    python -m benchmarks.perf_targets [--quick] [--threads N] [--device cpu|cuda] [--batch B]
                                      [--switches] [--compile MODE] [--clip-vision DIR --clip-text DIR]

The paper_clip setup (MDT with frozen CLIP goals, 224 px static, 84 px gripper, DDIM 10 steps,
fp32 on a CPU), frozen encoders included. Without CLIP weights (none can be downloaded here)
it times randomly initialised full-size towers (benchmarks/random_clip.py): a forward pass costs
the same whatever the weights.

- naive: what the authors' code does per step (docs/reference_impl.md, "Performance of the
  authors' code"), expressed with this project's modules: frozen CLIP re-encodes every goal
  image at every training step (model.encoder.goal_cache=off), vis, lang and CLA windows run
  separate encoder passes (fuse_batches=false), torch's default AdamW; every sentence is
  re-encoded with CLIP text at every step and every chunk, padded to 77 tokens as OpenAI's
  `clip.tokenize` does; the transformer encoder re-runs at every denoising step
  (cache_encoder=false) and the decoder recomputes its per-chunk work at every step
  (fast.precompute=false).
- fast: this project's defaults: goal embeddings from the per-frame cache (their reading is
  the data target's business, benchmarks/frozen_caches.py), fused passes, fused AdamW, sentence
  embeddings cached, encoder once per chunk, decoder work precomputed per chunk, the
  transformer's large linear layers on oneDNN-packed weights (CPU, fp32); `--compile`
  adds torch.compile; on a GPU, bf16 autocast and CUDA graphs for sampling.
- baseline "before": this project's path before the fast path existed (no caches or
  precompute, foreach AdamW), printed beside the naive one so both gains are visible.

Each ratio is paired: fast and naive alternate in the same loop (median of `reps`), so load
from other processes on a shared machine hits both alike. `--switches` adds one line per
fast-path switch: the step with it against the fast path without it.
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Callable

import torch
from torch import nn

from benchmarks.mdt_speed import INSTR, load_average, make_batch, make_obs, paired_medians
from models.config import FastPathConfig
from models.mdt.config import MDTConfig, paper_clip_config
from models.mdt.policy import MDTPolicy
from models.policy import Goal, PlayBatch, TrainBatch

TARGETS = {"train": 3.0, "latency": 2.0}


class AuthorsText(nn.Module):
    """The authors' language goal: CLIP text on the sentence padded to 77 tokens (OpenAI's
    clip.tokenize), re-encoded at every call (their `forward` calls the encoder each time)."""

    def __init__(self, enc: nn.Module) -> None:
        super().__init__()
        self.enc = enc

    @torch.no_grad()
    def forward(self, texts: list[str]) -> torch.Tensor:
        """B sentences -> (B, dim), nothing cached."""
        tok = self.enc.tokenizer(texts, padding="max_length", truncation=True, max_length=self.enc.max_length,
                                 return_tensors="pt")
        return self.enc._model()(**{k: v.to(self.enc.device) for k, v in tok.items()}).text_embeds.float()


def configs(vision: str, text: str, compile_mode: str, device: torch.device) -> dict[str, MDTConfig]:
    """The naive, before and fast paper_clip configs."""
    base = paper_clip_config(vision, text)
    off = dataclasses.replace(base.encoder, goal_cache="off")
    gpu = device.type == "cuda"
    fast = FastPathConfig(compile=compile_mode, cuda_graphs=gpu, inference_dtype="bfloat16" if gpu else "float32")
    return {
        "naive": dataclasses.replace(base, encoder=off, fuse_batches=False, cache_encoder=False,
                                     fast=FastPathConfig(precompute=False)),
        "before": dataclasses.replace(base, encoder=off, fast=FastPathConfig(precompute=False)),
        "fast": dataclasses.replace(base, fast=fast),
    }


def build(cfg: MDTConfig, device: torch.device, authors_text: bool = False) -> MDTPolicy:
    """A policy of `cfg` with seed-0 weights on `device` (the naive one with the authors' text path)."""
    torch.manual_seed(0)
    pol = MDTPolicy(cfg).to(device)
    if authors_text:
        pol.text_encoder = AuthorsText(pol.text_encoder)
    return pol


def with_goal_embeddings(pol: MDTPolicy, batch: PlayBatch) -> PlayBatch:
    """The batch with each goal image's frozen CLIP embedding, as the per-frame cache holds it."""
    (embedder,) = pol.frozen_embedders()

    def part(b: TrainBatch | None) -> TrainBatch | None:
        if b is None:
            return None
        return dataclasses.replace(b, goal_embedding=embedder.embed(b.goal_rgb_static).half())

    return PlayBatch(vis=part(batch.vis), lang=part(batch.lang))


def train_step(pol: MDTPolicy, batch: PlayBatch, fused: bool, autocast: bool) -> Callable[[], None]:
    """One fwd + bwd + AdamW step of `pol` on `batch` (fused AdamW or torch's default)."""
    params = [p for p in pol.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=1e-4, betas=(0.9, 0.9), weight_decay=0.05, **({"fused": True} if fused else {}))
    pol.train()
    dev = next(pol.parameters()).device

    def step() -> None:
        with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=autocast):
            loss, _ = pol.compute_loss(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    return step


def predict(pol: MDTPolicy, b: int, device: torch.device) -> Callable[[], torch.Tensor]:
    """One action chunk for b samples with a language goal."""
    pol.eval()
    obs = make_obs(pol.cfg, b, device)
    goal = Goal(lang=[INSTR[i % len(INSTR)] for i in range(b)])
    noise = torch.randn(b, pol.cfg.action_chunk, pol.cfg.action_dim, device=device)
    return lambda: pol.predict_actions(obs, goal, noise)


def verdict(ratio: float, target: float) -> str:
    """'met' or 'NOT met' against a target ratio."""
    return f"target >= {target:.1f}x: {'met' if ratio >= target else 'NOT met'}"


def run_train(cfgs: dict, device: torch.device, b: int, w: int, r: int) -> float:
    """Print train samples/s of fast, before and naive; return fast / naive."""
    batch = PlayBatch(vis=make_batch(cfgs["fast"], b, device, False), lang=make_batch(cfgs["fast"], b, device, True))
    gpu = device.type == "cuda"
    fast_pol = build(cfgs["fast"], device)
    fast = train_step(fast_pol, with_goal_embeddings(fast_pol, batch), fused=True, autocast=gpu)
    naive = train_step(build(cfgs["naive"], device, authors_text=True), batch, fused=False, autocast=False)
    before = train_step(build(cfgs["before"], device), batch, fused=False, autocast=False)
    t_fast, t_naive = paired_medians(fast, naive, device, w, r)
    _, t_before = paired_medians(fast, before, device, 0, max(3, r // 2))
    n = 2 * b
    ratio = t_naive / t_fast
    print(f"train B={b}+{b}: fast {n / t_fast:7.2f} samples/s ({t_fast:.2f} s/step) | naive {n / t_naive:7.2f} "
          f"({t_naive:.2f} s) | before {n / t_before:7.2f} ({t_before:.2f} s)")
    print(f"  -> training samples/s fast / naive x{ratio:.2f} ({verdict(ratio, TARGETS['train'])}); "
          f"fast / before x{t_before / t_fast:.2f}")
    return ratio


def run_latency(cfgs: dict, device: torch.device, w: int, r: int) -> float:
    """Print B=1 and B=8 chunk latency of fast, before and naive; return the B=1 naive / fast."""
    fast_pol, naive_pol, before_pol = (build(cfgs["fast"], device), build(cfgs["naive"], device, True),
                                       build(cfgs["before"], device))
    out = 0.0
    for b in (1, 8):
        fast = predict(fast_pol, b, device)
        t_fast, t_naive = paired_medians(fast, predict(naive_pol, b, device), device, w, r)
        _, t_before = paired_medians(fast, predict(before_pol, b, device), device, 0, max(3, r // 2))
        ratio = t_naive / t_fast
        line = f"latency B={b}: fast {t_fast * 1e3:7.1f} ms | naive {t_naive * 1e3:7.1f} ms | before {t_before * 1e3:7.1f} ms"
        print(line + f"  -> naive / fast x{ratio:.2f}, before / fast x{t_before / t_fast:.2f}"
              + (f" ({verdict(ratio, TARGETS['latency'])})" if b == 1 else ""))
        if b == 1:
            out = ratio
            if device.type == "cuda":
                print(f"  -> B=1 latency {t_fast * 1e3:.2f} ms on {torch.cuda.get_device_name(device)} "
                      f"(target < 10 ms: {'met' if t_fast < 0.010 else 'NOT met'})")
    return out


def run_switches(cfgs: dict, device: torch.device, b: int, w: int, r: int) -> None:
    """One line per fast-path switch: the fast path with it against the fast path without it."""
    fast = cfgs["fast"]
    batch = PlayBatch(vis=make_batch(fast, b, device, False), lang=make_batch(fast, b, device, True))
    base_pol = build(fast, device)
    emb_batch = with_goal_embeddings(base_pol, batch)
    gpu = device.type == "cuda"
    ref = train_step(base_pol, emb_batch, fused=True, autocast=gpu)
    train_cases = {
        "encoder.goal_cache (auto vs off)": (build(dataclasses.replace(fast, encoder=dataclasses.replace(
            fast.encoder, goal_cache="off")), device), batch, True),
        "fuse_batches (true vs false)": (build(dataclasses.replace(fast, fuse_batches=False), device), emb_batch, True),
        "train.fused_adamw (true vs false)": (build(fast, device), emb_batch, False),
        "fast.channels_last (true vs false)": (build(dataclasses.replace(fast, fast=dataclasses.replace(
            fast.fast, channels_last=False)), device), emb_batch, True),
    }
    print(f"switches, train step B={b}+{b} (time without / time with):")
    for name, (pol, bt, fused) in train_cases.items():
        t_with, t_without = paired_medians(ref, train_step(pol, bt, fused=fused, autocast=gpu), device, w, r)
        print(f"  {name:<38} x{t_without / t_with:.2f}  ({t_with:.2f} s vs {t_without:.2f} s)")
    lat_ref = predict(base_pol, 1, device)
    lat_cases = {
        "fast.precompute (true vs false)": dataclasses.replace(fast.fast, precompute=False),
        "fast.packed_linear (true vs false)": dataclasses.replace(fast.fast, packed_linear=False),
        "fast.channels_last (true vs false)": dataclasses.replace(fast.fast, channels_last=False),
        "cache_encoder (true vs false)": None,
    }
    if gpu:
        lat_cases["fast.cuda_graphs (true vs false)"] = dataclasses.replace(fast.fast, cuda_graphs=False)
        lat_cases["fast.inference_dtype (bf16 vs fp32)"] = dataclasses.replace(fast.fast, inference_dtype="float32")
    print("switches, chunk latency B=1 (time without / time with):")
    for name, fp in lat_cases.items():
        cfg = dataclasses.replace(fast, cache_encoder=False) if fp is None else dataclasses.replace(fast, fast=fp)
        t_with, t_without = paired_medians(lat_ref, predict(build(cfg, device), 1, device), device, w, r)
        print(f"  {name:<38} x{t_without / t_with:.2f}  ({t_with * 1e3:.1f} ms vs {t_without * 1e3:.1f} ms)")


def main() -> None:
    """Parse arguments, print the conditions, then each target's measured ratio."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--batch", type=int, default=None, help="training windows per dataset (CPU 8, GPU 128)")
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (CPU)")
    ap.add_argument("--switches", action="store_true", help="also each fast-path switch's own gain")
    ap.add_argument("--compile", default="off", help="torch.compile mode of the fast path (default off)")
    ap.add_argument("--only", choices=["train", "latency"], default=None)
    ap.add_argument("--clip-vision", default="", help="a CLIP ViT-B/16 save_pretrained dir (default: random)")
    ap.add_argument("--clip-text", default="", help="a CLIP ViT-B/32 text save_pretrained dir (default: random)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    vision, text = args.clip_vision, args.clip_text
    weights = "local CLIP weights"
    if not (vision and text):
        from benchmarks.random_clip import random_clip_dirs

        vision, text = random_clip_dirs()
        weights = "random full-size CLIP (ViT-B/16 image, ViT-B/32 text) from transformers' configs"
    b = args.batch or (128 if device.type == "cuda" else 8)
    w, r = (1, 3) if args.quick else (1, 5)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"
    print(f"== paper_clip on {name}, torch {torch.__version__}, {torch.get_num_threads()} threads, {weights} ==")
    print(f"load average before: {load_average()}")
    cfgs = configs(vision, text, args.compile, device)
    ratios = {}
    if args.only in (None, "train"):
        ratios["train"] = run_train(cfgs, device, b, w, r)
    if args.only in (None, "latency"):
        ratios["latency"] = run_latency(cfgs, device, w, r)
    if args.switches:
        run_switches(cfgs, device, b, w, r)
    print(f"load average after: {load_average()}")
    print("summary: " + ", ".join(f"{k} x{v:.2f} (target {TARGETS[k]:.0f}x)" for k, v in ratios.items()))


if __name__ == "__main__":
    main()
