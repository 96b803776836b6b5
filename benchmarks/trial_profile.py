"""Where a smoke trial's time goes: one training step and one evaluation chunk, part by part.

    python -m benchmarks.trial_profile [--reps 7] [--batch 32] [--threads 1] [--device cpu]
                                       [--quick] [--no-sim]

Training: one step of the smoke preset (models/mdt/config.py `smoke_config`) on B vis + B lang
windows (configs/playtable_smoke.yaml: 32 + 32), as a trial runs it: compute_loss, backward, the
gradient-norm check and clipping (grad_clip 1.0), fused AdamW, the EMA update (platform/module.py,
mirrored here in plain torch so that this part runs wherever torch does). Evaluation: one action
chunk at B=1 through the eval-time fast path (cfg.fast defaults), then the play table executing it
as an eval worker does (platform/eval/workers.py ChainWorker), when pybullet is importable.

Attribution: each part is a named range around the policy's own methods, wrapped in this process
only (models/ is not changed); a range's time excludes the ranges nested in it, and what no range
covers is printed as "unattributed". Backward is split by autograd node hooks: a node belongs to
the range that created it (autograd sequence numbers), nodes created outside every range are
"glue ops"; runs without those hooks alternate with the profiled ones and their median is printed
beside the table's, so the hooks' cost (in the "engine" row) is visible. FLOPs come from
torch.utils.flop_counter on one extra step of the same calls: it counts matmuls, convolutions and
attention only, so elementwise parts (optimizer, EMA, norms, preprocessing) show none. "Peak" is a 1024^3 fp32 matmul in this process, timed before and after.
"""

from __future__ import annotations

import argparse
import bisect
import contextlib
import datetime
import functools
import statistics
import subprocess
import sys
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from typing import Any

import torch
from torch.utils import flop_counter
from torch.utils.flop_counter import FlopCounterMode

import models.mdt.mgf as mgf_module
import models.mdt.policy as mdt_module
from benchmarks.mdt_speed import INSTR, load_average, make_batch, make_obs
from models.mdt.config import MDTConfig, smoke_config
from models.mdt.policy import MDTPolicy
from models.policy import Goal, Observation, PlayBatch

PRE = "data: image preprocessing"
RESNETS = ("ResNet static", "ResNet gripper", "ResNet goal")
TOKENS = "goal & proprio tokens"
ENCODER = "transformer encoder"
DECODER = "diffusion decoder"
SM_LOSS = "score-matching loss"
MGF = "MGF decoder"
CLA = "CLA"
FORWARD_PARTS = (PRE, *RESNETS, TOKENS, ENCODER, DECODER, SM_LOSS, MGF, CLA)
BWD = "backward: "
BWD_ENGINE = BWD + "engine, zero_grad"
BWD_GLUE = BWD + "glue ops"  # cat, slicing and loss sums of compute_loss, outside every range
BWD_ACC = BWD + "grad accumulation"
BACKWARD_PARTS = tuple(BWD + p for p in FORWARD_PARTS if p != PRE) + (BWD_GLUE, BWD_ACC, BWD_ENGINE)
GRAD_CLIP = "grad norm + clip"
OPTIM = "optimizer (fused AdamW)"
EMA = "EMA"
TRAIN_PARTS = FORWARD_PARTS + BACKWARD_PARTS + (GRAD_CLIP, OPTIM, EMA)
SAMPLER = "diffusion decoder (10 DDIM steps)"
SIM_STEP, SIM_RENDER, SIM_ORACLE = "sim: physics, IK, state", "sim: render", "sim: task oracle"
EVAL_PARTS = (PRE, RESNETS[0], RESNETS[1], TOKENS, ENCODER, SAMPLER)
SIM_PARTS = (SIM_STEP, SIM_RENDER, SIM_ORACLE)
UNATTRIBUTED = "unattributed"

_PROBE = torch.zeros((), requires_grad=True)


def _register_cpu_attention_flops() -> None:
    """Count SDPA's CPU kernels too: torch's FLOP table names only the GPU ones."""
    reg = flop_counter.flop_registry
    fwd = torch.ops.aten._scaled_dot_product_flash_attention_for_cpu
    bwd = torch.ops.aten._scaled_dot_product_flash_attention_for_cpu_backward
    if fwd not in reg:
        flop_counter.register_flop_formula(fwd)(
            lambda q, k, v, *args, out_shape=None, **kw: flop_counter.sdpa_flop_count(q, k, v))
    if bwd not in reg:
        flop_counter.register_flop_formula(bwd)(
            lambda g, q, k, v, *args, out_shape=None, **kw: flop_counter.sdpa_backward_flop_count(g, q, k, v))


def _next_sequence_nr() -> int:
    """The autograd sequence number the next node created on this thread will be near (a probe)."""
    return (_PROBE * 1.0).grad_fn._sequence_nr()


class PartClock:
    """Exclusive wall time and FLOPs of named ranges that may nest, and which range created
    each autograd node (so that backward time can be charged to its forward part)."""

    def __init__(self, device: torch.device) -> None:
        self.device = device
        self.counter: FlopCounterMode | None = None
        self.track_nodes = False
        self.times: dict[str, float] = defaultdict(float)
        self.flops: dict[str, int] = defaultdict(int)
        self.segments: list[tuple[int, str | None]] = []
        self._stack: list[list[Any]] = []  # [name, t0, child seconds, flops0, child flops]

    def reset(self) -> None:
        """Forget the accumulated times, FLOPs and node ranges (start of a rep)."""
        self.times, self.flops, self.segments = defaultdict(float), defaultdict(int), []
        if self._stack:
            raise RuntimeError(f"PartClock: ranges still open: {[f[0] for f in self._stack]}")

    def now(self) -> float:
        """Wall-clock seconds after the device's queued work (GPU timings are real)."""
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        return time.perf_counter()

    def _flops(self) -> int:
        return self.counter.get_total_flops() if self.counter is not None else 0

    def _mark(self) -> None:
        """Record that the nodes created from here on belong to the innermost open range."""
        if self.track_nodes and torch.is_grad_enabled():
            self.segments.append((_next_sequence_nr(), self._stack[-1][0] if self._stack else None))

    def enter(self, name: str) -> None:
        """Open range `name` inside the current one."""
        self._stack.append([name, self.now(), 0.0, self._flops(), 0])
        self._mark()

    def exit(self) -> None:
        """Close the innermost range; its time and FLOPs less its children's are its own."""
        t, f = self.now(), self._flops()
        name, t0, child_s, f0, child_f = self._stack.pop()
        self.times[name] += (t - t0) - child_s
        self.flops[name] += (f - f0) - child_f
        if self._stack:
            self._stack[-1][2] += t - t0
            self._stack[-1][4] += f - f0
        self._mark()

    @contextlib.contextmanager
    def part(self, name: str) -> Iterator[None]:
        """A range around a block of code."""
        self.enter(name)
        try:
            yield
        finally:
            self.exit()

    def wrap(self, fn: Callable, name: str) -> Callable:
        """`fn` run inside range `name`."""

        @functools.wraps(fn)
        def ranged(*args: Any, **kwargs: Any) -> Any:
            with self.part(name):
                return fn(*args, **kwargs)

        return ranged

    def part_of_node(self, node: Any) -> str:
        """The backward row of an autograd node: its creating range's, glue, or accumulation."""
        if type(node).__name__ == "AccumulateGrad":
            return BWD_ACC
        i = bisect.bisect_right(self.segments, node._sequence_nr(), key=lambda s: s[0]) - 1
        name = self.segments[i][1] if i >= 0 else None
        return BWD + name if name is not None else BWD_GLUE

    def hook_backward(self, loss: torch.Tensor) -> int:
        """Put a range around every node of loss's graph (its backward row); returns the count."""
        seen: set[int] = set()
        todo = [loss.grad_fn]
        while todo:
            node = todo.pop()
            if node is None or id(node) in seen:
                continue
            seen.add(id(node))
            name = self.part_of_node(node)
            node.register_prehook(lambda grad_out, name=name: self.enter(name))
            node.register_hook(lambda grad_in, grad_out: self.exit())
            todo.extend(fn for fn, _ in node.next_functions)
        return len(seen)


@contextlib.contextmanager
def patched(obj: Any, name: str, value: Any) -> Iterator[None]:
    """Set obj.name to value for the block, then restore it (module functions of models/)."""
    old = getattr(obj, name)
    setattr(obj, name, value)
    try:
        yield
    finally:
        setattr(obj, name, old)


@contextlib.contextmanager
def instrumented(pol: MDTPolicy, clock: PartClock) -> Iterator[None]:
    """Ranges around the policy's parts, on this instance and its module's functions only."""
    tf = pol.transformer
    pol._image = clock.wrap(pol._image, PRE)
    pol.static_encoder.forward = clock.wrap(pol.static_encoder.forward, RESNETS[0])
    pol.gripper_encoder.forward = clock.wrap(pol.gripper_encoder.forward, RESNETS[1])
    if pol.goal_encoder is not None:
        pol.goal_encoder.forward = clock.wrap(pol.goal_encoder.forward, RESNETS[2])
    pol.text_encoder.forward = clock.wrap(pol.text_encoder.forward, TOKENS)
    if pol.proprio_encoder is not None:
        pol.proprio_encoder.forward = clock.wrap(pol.proprio_encoder.forward, TOKENS)
    tf.embed_goal_image = clock.wrap(tf.embed_goal_image, TOKENS)
    tf.embed_goal_lang = clock.wrap(tf.embed_goal_lang, TOKENS)
    tf.encode = clock.wrap(tf.encode, ENCODER)
    tf.decode = clock.wrap(tf.decode, DECODER)
    pol._sample = clock.wrap(pol._sample, SAMPLER)
    if pol.cla is not None:
        pol.cla.forward = clock.wrap(pol.cla.forward, CLA)
    with contextlib.ExitStack() as stack:
        for mod, name, part in ((mdt_module, "score_matching_loss", SM_LOSS),
                                (mdt_module, "training_sigmas", SM_LOSS),
                                (mdt_module, "part_means", SM_LOSS),
                                (mdt_module, "mgf_part_losses", MGF),
                                (mdt_module, "cat_observations", PRE),
                                (mgf_module, "preprocess_images", PRE)):
            stack.enter_context(patched(mod, name, clock.wrap(getattr(mod, name), part)))
        yield


def ema_update(ema: dict[str, torch.Tensor], pol: torch.nn.Module, step: int) -> None:
    """platform/module.py's EMA update (decay 1 - (1 + step)^-2/3, capped at 0.999), in torch."""
    decay = min(0.999, 1.0 - (1.0 + step) ** (-2.0 / 3.0))
    with torch.no_grad():
        for name, value in pol.state_dict().items():
            if value.dtype.is_floating_point:
                ema[name].mul_(decay).add_(value.detach(), alpha=1.0 - decay)
            else:
                ema[name].copy_(value)


class TrainStep:
    """One training step of a trial, run under a PartClock."""

    def __init__(self, cfg: MDTConfig, batch: int, device: torch.device, clock: PartClock) -> None:
        torch.manual_seed(0)
        self.clock = clock
        self.pol = MDTPolicy(cfg).to(device).train()
        self.params = [p for p in self.pol.parameters() if p.requires_grad]
        # configs/playtable_smoke.yaml and platform/config/schema.py TrainConfig: lr 2e-3,
        # betas (0.9, 0.9), weight decay 0.05, fused_adamw true, grad_clip 1.0
        self.opt = torch.optim.AdamW(self.params, lr=2e-3, betas=(0.9, 0.9), weight_decay=0.05, fused=True)
        self.sched = torch.optim.lr_scheduler.LambdaLR(self.opt, lambda s: 1.0)
        self.ema = {k: v.detach().clone() for k, v in self.pol.state_dict().items()}
        self.batch = PlayBatch(vis=make_batch(cfg, batch, device, False), lang=make_batch(cfg, batch, device, True))
        self.step_no = 0

    def __call__(self) -> float:
        """Run one step; returns its wall seconds (the graph walk for hooks is not counted)."""
        c, pol = self.clock, self.pol
        torch.manual_seed(1_000_003 + self.step_no)  # PolicyModule seeds every step
        t0 = c.now()
        loss, _ = pol.compute_loss(self.batch)
        t1 = c.now()
        if c.track_nodes:
            c.hook_backward(loss)
        t2 = c.now()
        with c.part(BWD_ENGINE):
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
        with c.part(GRAD_CLIP):
            if not bool(torch.isfinite(loss.detach())):
                raise RuntimeError("non-finite loss")
            grads = [p.grad.detach() for p in self.params if p.grad is not None]
            float(torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in grads])))
            torch.nn.utils.clip_grad_norm_(self.params, 1.0)
        with c.part(OPTIM):
            self.opt.step()
            self.sched.step()
        with c.part(EMA):
            ema_update(self.ema, pol, self.step_no)
        self.step_no += 1
        return (t1 - t0) + (c.now() - t2)


class EvalChunk:
    """One evaluation chunk: predict_actions at B=1 (fast path), then the play table runs it."""

    def __init__(self, pol: MDTPolicy, cfg: MDTConfig, device: torch.device, clock: PartClock, sim: bool) -> None:
        self.pol, self.cfg, self.device, self.clock = pol, cfg, device, clock
        self.goal = Goal(lang=[INSTR[0]])
        self.worker = self._worker(cfg, clock) if sim else None
        self.obs = self.worker.start_task("open_drawer") if self.worker is not None else None
        self.fixed = make_obs(cfg, 1, device)
        self.noise = torch.randn(1, cfg.action_chunk, cfg.action_dim)

    @staticmethod
    def _worker(cfg: MDTConfig, clock: PartClock) -> Any:
        """An eval worker on the play table at the preset's image sizes, its calls ranged."""
        import numpy as np

        from platform.config.playtable import PlayTableConfig
        from platform.envs.playtable import states
        from platform.eval.workers import ChainWorker

        w = ChainWorker(PlayTableConfig(image_size_static=cfg.image_size_static,
                                        image_size_gripper=cfg.image_size_gripper))
        w.start_chain(states.random_symbolic_state(np.random.default_rng(0)), seed=0)
        w.env.step = clock.wrap(w.env.step, SIM_STEP)
        w.env.render = clock.wrap(w.env.render, SIM_RENDER)
        w.oracle.get_task_info_for_set = clock.wrap(w.oracle.get_task_info_for_set, SIM_ORACLE)
        return w

    def _observation(self) -> Observation:
        """The worker's observation as the eval runner hands it to the policy (B=1)."""
        if self.obs is None:
            return self.fixed
        with self.clock.part(PRE):
            o, dev = self.obs, self.device
            return Observation(rgb_static=torch.from_numpy(o["rgb_static"][None]).to(dev),
                               rgb_gripper=torch.from_numpy(o["rgb_gripper"][None]).to(dev),
                               robot_obs=torch.from_numpy(o["robot_obs"][None]).float().to(dev))

    def __call__(self) -> float:
        """Run one chunk; returns its wall seconds."""
        t0 = self.clock.now()
        actions = self.pol.predict_actions(self._observation(), self.goal, noise=self.noise)
        if self.worker is not None:
            acts = actions[0].cpu().numpy()
            self.obs, _, _ = self.worker.run_chunk(acts, len(acts))
        return self.clock.now() - t0


def gemm_peak(n: int, reps: int, device: torch.device, dtype: torch.dtype = torch.float32) -> float:
    """GFLOP/s of an n x n x n matmul in `dtype` in this process (median of reps)."""
    a, b = (torch.randn(n, n, device=device, dtype=dtype) for _ in range(2))
    clock = PartClock(device)
    for _ in range(2):
        a @ b
    ts = []
    for _ in range(reps):
        t = clock.now()
        a @ b
        ts.append(clock.now() - t)
    return 2 * n**3 / statistics.median(ts) / 1e9


def _timed_rep(run: Callable[[], float], clock: PartClock, parts: tuple[str, ...]) -> dict[str, float]:
    """One run: seconds per part, UNATTRIBUTED (the whole less its parts) and "total"."""
    clock.reset()
    total = run()
    unknown = set(clock.times) - set(parts)
    if unknown:
        raise RuntimeError(f"ranges outside the table: {sorted(unknown)}")
    out = {p: clock.times.get(p, 0.0) for p in parts}
    out[UNATTRIBUTED] = total - sum(clock.times.values())
    out["total"] = total
    return out


def profile(run: Callable[[], float], clock: PartClock, parts: tuple[str, ...], warmup: int, reps: int,
            hooks: bool) -> tuple[dict[str, float], dict[str, int], float]:
    """Median seconds per part (and UNATTRIBUTED, "total") over reps, FLOPs per part from one
    counted run, and the median whole of as many runs without node hooks (0 without `hooks`).

    With `hooks` every timed run has a range around each backward node, and runs without them
    alternate with those (load from other processes hits both alike): the difference of the two
    medians is the hooks' own cost, which the table carries in its BWD_ENGINE row."""
    for _ in range(warmup):
        clock.reset()
        run()
    timed: dict[str, list[float]] = defaultdict(list)
    plain = []
    for _ in range(reps):
        clock.track_nodes = hooks
        for k, v in _timed_rep(run, clock, parts).items():
            timed[k].append(v)
        clock.track_nodes = False
        if hooks:
            plain.append(_timed_rep(run, clock, parts)["total"])
    clock.reset()
    with FlopCounterMode(display=False) as counter:
        clock.counter, clock.track_nodes = counter, hooks
        try:
            run()
        finally:
            clock.counter, clock.track_nodes = None, False
    flops = dict(clock.flops)
    clock.reset()
    return {k: statistics.median(v) for k, v in timed.items()}, flops, statistics.median(plain) if plain else 0.0


def table(med: dict[str, float], flops: dict[str, int], parts: tuple[str, ...], peak: float) -> list[dict]:
    """Rows {part, ms, share, gflop, gflops, pct_peak} of the parts present, then unattributed."""
    rows = []
    total = med["total"]
    for p in (*parts, UNATTRIBUTED):
        if p not in med:
            continue
        s, f = med[p], flops.get(p, 0)
        rate = f / s / 1e9 if f and s > 0 else None
        rows.append({"part": p, "ms": 1e3 * s, "share": s / total, "gflop": f / 1e9,
                     "gflops": rate, "pct_peak": None if rate is None else 100 * rate / peak})
    return rows


def markdown(rows: list[dict], total_ms: float, title: str) -> str:
    """The rows as a markdown table, with a total line."""
    out = [f"| {title} | ms | share | GFLOP | GFLOP/s | % of GEMM peak |", "|---|---:|---:|---:|---:|---:|"]
    for r in rows:
        rate = "" if r["gflops"] is None else f"{r['gflops']:.1f}"
        pct = "" if r["pct_peak"] is None else f"{r['pct_peak']:.1f}"
        gflop = f"{r['gflop']:.3f}" if r["gflop"] else ""
        out.append(f"| {r['part']} | {r['ms']:.1f} | {100 * r['share']:.1f}% | {gflop} | {rate} | {pct} |")
    f_all = sum(r["gflop"] for r in rows)
    rate = f_all / (total_ms / 1e3)
    out.append(f"| **whole (median)** | **{total_ms:.1f}** | {100 * sum(r['share'] for r in rows):.1f}% "
               f"| {f_all:.3f} | {rate:.1f} | |")
    return "\n".join(out)


def _sim_available() -> bool:
    """Whether the play table (pybullet) can be built here."""
    try:
        import pybullet  # noqa: F401

        from platform.eval.workers import ChainWorker  # noqa: F401
    except ImportError:
        return False
    return True


def _commit() -> str:
    """This checkout's commit (and '+dirty' when the work tree differs), or 'unknown'."""
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                               text=True, check=True).stdout.strip()
        return sha + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def main(argv: list[str] | None = None) -> dict:
    """Profile one training step and one evaluation chunk; print the tables; return the rows."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=7, help="timed repetitions of each (median)")
    ap.add_argument("--batch", type=int, default=32, help="windows per dataset (B vis + B lang)")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads (a sweep trial: 1)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--gemm", type=int, default=1024, help="side of the peak matmul")
    ap.add_argument("--quick", action="store_true", help="B=2+2, a 256 GEMM, one warm-up: a smoke test")
    ap.add_argument("--no-sim", action="store_true", help="evaluation chunk without the play table")
    args = ap.parse_args(argv)
    if args.reps < 1:
        ap.error(f"--reps must be >= 1, got {args.reps}")
    batch, gemm, warmup = (2, 256, 0) if args.quick else (args.batch, args.gemm, 2)
    e_reps = args.reps if args.quick else 3 * args.reps  # a chunk is short: more reps, same cost
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    _register_cpu_attention_flops()
    cfg = smoke_config()
    sim = not args.no_sim and device.type == "cpu" and _sim_available()
    cmd = "python -m benchmarks.trial_profile " + " ".join(sys.argv[1:] if argv is None else argv)
    print(f"$ {cmd}\ncommit {_commit()}, {datetime.date.today()}, torch {torch.__version__}, "
          f"{args.threads} thread(s), {device}")
    print(f"load average before: {load_average()}")
    gemm_reps = max(3, args.reps)
    peak_before = gemm_peak(gemm, gemm_reps, device)
    print(f"GEMM peak before: {peak_before:.1f} GFLOP/s ({gemm}^3 fp32 matmul, median of {gemm_reps})")

    clock = PartClock(device)
    step = TrainStep(cfg, batch, device, clock)
    with instrumented(step.pol, clock):
        t_med, t_flops, t_plain = profile(step, clock, TRAIN_PARTS, warmup, args.reps, hooks=True)
        step.pol.eval()
        chunk = EvalChunk(step.pol, cfg, device, clock, sim)
        e_parts = EVAL_PARTS + (SIM_PARTS if sim else ())
        e_med, e_flops, _ = profile(chunk, clock, e_parts, warmup, e_reps, hooks=False)
        if chunk.worker is not None:
            chunk.worker.env.close()
    peak_after = gemm_peak(gemm, gemm_reps, device)
    peak = max(peak_before, peak_after)
    # what the bf16 lever could reach at best on this core (AVX512-BF16 / AMX; else slower)
    bf16 = gemm_peak(gemm, gemm_reps, device, torch.bfloat16)
    train_rows = table(t_med, t_flops, TRAIN_PARTS, peak)
    eval_rows = table(e_med, e_flops, e_parts, peak)
    print(f"GEMM peak after: {peak_after:.1f} GFLOP/s; '% of GEMM peak' uses the larger, {peak:.1f}; "
          f"the same GEMM in bf16: {bf16:.1f} GFLOP/s")
    print(f"\nTraining step, smoke preset, B={batch}+{batch}, median of {args.reps} (without the backward "
          f"node hooks: {1e3 * t_plain:.1f} ms)\n")
    print(markdown(train_rows, 1e3 * t_med["total"], "training step part"))
    sim_note = "with the play table" if sim else "without the simulator"
    print(f"\nEvaluation chunk, B=1, eval-time fast path, {sim_note}, median of {e_reps}\n")
    print(markdown(eval_rows, 1e3 * e_med["total"], "evaluation chunk part"))
    print(f"\nload average after: {load_average()}")
    return {"train": train_rows, "eval": eval_rows, "train_ms": 1e3 * t_med["total"],
            "eval_ms": 1e3 * e_med["total"], "train_plain_ms": 1e3 * t_plain,
            "peak_before": peak_before, "peak_after": peak_after, "bf16_peak": bf16, "sim": sim}


if __name__ == "__main__":
    main()
