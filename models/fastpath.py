"""The fast path's machinery (models.config.FastPathConfig): autocast, torch.compile, CUDA graphs.

Everything here changes how a policy computes, never what: the plain path is the reference, and
tests/test_fast_path.py (CPU) and benchmarks/gpu_check.py (GPU) check that the outputs agree.

- `inference_autocast`: bf16 autocast around `predict_actions` (inference_dtype="bfloat16").
- `prepared_net`: the MDT decoder with its per-chunk work done once (FastPathConfig.precompute),
  its step optionally compiled (FastPathConfig.compile).
- `graphed_sample`: the whole sampling loop captured once per batch size as a CUDA graph and
  replayed (FastPathConfig.cuda_graphs). The samplers never read the device inside the loop
  (models/diffusion/sampling.py), which is what makes the capture possible.
- `compiled`: torch.compile of a module or method (FastPathConfig.compile), once per owner.
- `packed_linears`: a copy of a module whose large linear layers run oneDNN on weights reordered
  once (FastPathConfig.packed_linear); `packs_linears` says when that applies.
"""

from __future__ import annotations

import contextlib
import copy
import weakref
from collections.abc import Callable, Iterator
from dataclasses import astuple, dataclass
from typing import Any

import torch
from torch import nn

from models.config import FastPathConfig
from models.diffusion.action_diffusion import sample_actions_prepared, sampling_sigmas


@contextlib.contextmanager
def inference_autocast(fast: FastPathConfig, device: torch.device) -> Iterator[None]:
    """bf16 autocast on `device` when fast.inference_dtype asks for it, else nothing.

    The weight-cast cache is off: inside a CUDA-graph capture the casts must be graph work too.
    """
    if fast.inference_dtype != "bfloat16":
        yield
        return
    with torch.autocast(device.type, dtype=torch.bfloat16, cache_enabled=False):
        yield


def compiled(fn: Callable, owner: nn.Module, name: str, mode: str) -> Callable:
    """`fn` (`owner` itself or one of its methods) under torch.compile in `mode`, compiled once
    per owner and kept on it (outside the module tree and state_dict); "off": fn itself."""
    if mode == "off":
        return fn
    per_owner = owner.__dict__.setdefault("_compiled", {})
    key = (name, mode)
    if key not in per_owner:
        per_owner[key] = torch.compile(fn, mode=mode, dynamic=False)
    return per_owner[key]


def prepared_net(tf: nn.Module, context: torch.Tensor, compile_mode: str = "off") -> Callable:
    """A `PrepareFn` for sample_actions_prepared: MDT's decoder with its folded cross-attention and adaLN
    modulations computed once per chunk, and its step compiled when compile_mode is not "off"."""
    step = compiled(tf.decode_step, tf, "decode_step", compile_mode)

    def prepare(c_noise: torch.Tensor) -> Callable[[torch.Tensor, int], torch.Tensor]:
        folded, mods = tf.prepare_decoding(context, c_noise)
        # one level's modulations per step, sliced here so the (compiled) step sees fixed shapes
        per_level = [[tuple(t[i : i + 1] for t in m) for m in mods] for i in range(c_noise.shape[0])]

        def net_i(x_in: torch.Tensor, i: int) -> torch.Tensor:
            return step(x_in, folded, per_level[i])

        return net_i

    return prepare


# Linear layers with at least this many weights are packed (`python -m benchmarks.packed_linear`,
# one core, 10 rows). Below it oneDNN's call overhead (20-35 us) can lose to MKL: the smoke
# preset's 128-wide attention layers x0.61-0.81 on an AVX-512 EPYC (x0.42-0.92 on an AVX2 one),
# its decoder step's four layers 120 against 108 us; the paper's 512-wide layers gain x1.6-2.7
# there (x1.00-1.25 on the AVX2 core).
PACK_MIN_WEIGHTS = 512 * 512


def packs_linears(fast: FastPathConfig, x: torch.Tensor) -> bool:
    """Whether fast.packed_linear applies to inputs like `x`: fp32 on the CPU, eager, no autograd,
    no autocast, and a torch built with oneDNN."""
    return (fast.packed_linear and fast.compile == "off" and x.device.type == "cpu"
            and x.dtype == torch.float32 and not torch.is_grad_enabled()
            and not torch.is_autocast_enabled("cpu") and torch.backends.mkldnn.is_available())


class PackedLinear(nn.Module):
    """An nn.Linear's function on oneDNN with its weight reordered once into oneDNN's blocked
    layout: each call then skips MKL's per-call packing, which dominates at a decoder step's
    10 rows. It keeps the original `weight` and `bias` (shared, not copied), so code that reads
    them (Attention.fold_context) still works; inference only (no autograd through the op)."""

    def __init__(self, linear: nn.Linear) -> None:
        super().__init__()
        self.in_features, self.out_features = linear.in_features, linear.out_features
        self.weight = linear.weight
        self.bias = linear.bias
        with torch.no_grad():
            self._packed = torch.ops.mkldnn._reorder_linear_weight(linear.weight.detach())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(..., in_features) -> (..., out_features), as the nn.Linear it packs."""
        bias = None if self.bias is None else self.bias.detach()
        return torch.ops.mkldnn._linear_pointwise(x, self._packed, bias, "none", [], "")


def _is_large(m: nn.Module) -> bool:
    """Whether `m` is an nn.Linear worth packing (PACK_MIN_WEIGHTS)."""
    return isinstance(m, nn.Linear) and m.weight.numel() >= PACK_MIN_WEIGHTS


def _packed_copy(m: nn.Module) -> nn.Module:
    """`m` with its large linears replaced by PackedLinear: copies only the modules on the way
    to one; every other submodule, parameter and buffer is shared with `m`."""
    if _is_large(m):
        return PackedLinear(m)
    if not any(_is_large(sub) for sub in m.modules()):
        return m
    out = copy.copy(m)  # a new __dict__; its _parameters and _buffers dicts stay shared
    out._modules = {name: (None if child is None else _packed_copy(child)) for name, child in m._modules.items()}
    return out


# module -> (weights key, packed copy). Kept outside the module so that a policy stays picklable
# and deep-copyable (oneDNN's opaque tensors have no storage); weak, so it dies with the module.
_PACKED: weakref.WeakKeyDictionary[nn.Module, tuple[tuple, nn.Module]] = weakref.WeakKeyDictionary()


def packed_linears(module: nn.Module) -> nn.Module:
    """`module` with its linear layers of at least PACK_MIN_WEIGHTS weights on oneDNN packed
    weights (PackedLinear); `module` itself when it has none. The copy is cached and rebuilt
    when any of those weights changes storage or is updated in place (an optimiser step,
    load_state_dict, .to()) and when a submodule's train/eval mode changes."""
    mods = list(module.modules())
    large = [m.weight for m in mods if _is_large(m)]
    if not large:
        return module
    # the copied modules hold their own `training` flags: a mode change rebuilds too
    key = (tuple(m.training for m in mods), tuple((w.data_ptr(), w._version, w.device, w.dtype) for w in large))
    hit = _PACKED.get(module)
    if hit is not None and hit[0] == key:
        return hit[1]
    packed = _packed_copy(module)
    _PACKED[module] = (key, packed)
    return packed


@dataclass
class _Graph:
    """One captured sampling loop: its static inputs and output."""

    graph: Any  # torch.cuda.CUDAGraph
    context: torch.Tensor
    noise: torch.Tensor
    out: torch.Tensor


def _graph_key(policy: nn.Module, context: torch.Tensor, noise: torch.Tensor) -> tuple:
    """What a captured graph depends on: shapes, dtypes, sampling settings, where the weights live."""
    first = next(policy.parameters())
    return (tuple(context.shape), context.dtype, tuple(noise.shape), astuple(policy.cfg.diffusion),
            policy.cfg.fast.inference_dtype, first.data_ptr(), torch.is_autocast_enabled("cuda"))


def graphed_sample(policy: nn.Module, context: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
    """MDT's sampling loop from `context` (B, N, D) and `noise` (B, T, A) as a replayed CUDA graph.

    Captured on first use per key (`_graph_key`): two warm-up runs on a side stream, then the
    capture; later calls copy their inputs into the static buffers and replay. In training mode
    (dropout draws random numbers) it falls back to the uncaptured loop.
    """
    cfg = policy.cfg
    tf = policy.transformer
    if policy.training:
        return sample_actions_prepared(cfg.diffusion, prepared_net(tf, context), noise)
    graphs = policy.__dict__.setdefault("_cuda_graphs", {})
    key = _graph_key(policy, context, noise)
    g = graphs.get(key)
    if g is None:
        g = graphs[key] = _capture(cfg, tf, context, noise)
    g.context.copy_(context)
    g.noise.copy_(noise)
    g.graph.replay()
    return g.out.clone()


def _capture(cfg: Any, tf: nn.Module, context: torch.Tensor, noise: torch.Tensor) -> _Graph:
    """Capture the sampling loop on static copies of context and noise (see graphed_sample)."""
    ctx_buf, noise_buf = context.clone(), noise.clone()
    cpu = sampling_sigmas(cfg.diffusion, "cpu")
    host, sigmas = cpu.tolist(), cpu.to(context.device)

    def run() -> torch.Tensor:
        return sample_actions_prepared(cfg.diffusion, prepared_net(tf, ctx_buf), noise_buf, sigmas, host)

    side = torch.cuda.Stream()
    side.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(side):
        for _ in range(2):  # warm-up: library handles and kernels chosen before the capture
            run()
    torch.cuda.current_stream().wait_stream(side)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        out = run()
    return _Graph(graph, ctx_buf, noise_buf, out)


__all__ = ["inference_autocast", "compiled", "prepared_net", "graphed_sample", "PACK_MIN_WEIGHTS",
           "packs_linears", "PackedLinear", "packed_linears"]
