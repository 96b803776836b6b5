"""Why `model.fast.packed_linear` pays, and where: MKL against oneDNN-packed linear layers.

    python -m benchmarks.packed_linear [--threads N] [--reps R]

1. Per layer shape of the paper's and the smoke preset's transformers, at the 10 rows of a
   B=1 decoder step and the 40 of B=4: torch's nn.Linear (MKL, which packs its weight at every
   call) against models.fastpath.PackedLinear (weight reordered once). Ratios above 1 favour
   packing; models.fastpath.PACK_MIN_WEIGHTS is where they cross 1 on the machine measured.
2. One decoder step of the paper preset at B=1 (after `prepare_decoding`), unpacked against
   packed, and the time to stream the same weights once (`sum` over each weight matrix): how far
   each is from memory bandwidth.

Every pair is timed alternately in this process (benchmarks.mdt_speed.paired_medians). Torch only.
"""

from __future__ import annotations

import argparse
import time

import torch
from torch import nn

from benchmarks.mdt_speed import load_average, paired_medians
from models.fastpath import PACK_MIN_WEIGHTS, PackedLinear, packed_linears
from models.mdt.config import PRESETS
from models.mdt.transformer import MDTTransformer


def layer_shapes(preset: str) -> dict[str, tuple[int, int]]:
    """(in, out) of each distinct linear layer of a preset's transformer decoder block."""
    t = PRESETS[preset]().transformer
    d, r = t.dim, t.mlp_ratio
    return {"self-attn qkv": (d, 3 * d), "q / proj": (d, d), "mlp fc1": (d, r * d), "mlp fc2": (r * d, d),
            "adaLN": (d, 6 * d)}


def time_layers(reps: int) -> None:
    """Print MKL against packed per layer shape and row count."""
    dev = torch.device("cpu")
    for preset in ("paper", "smoke"):
        for name, (fan_in, fan_out) in layer_shapes(preset).items():
            lin = nn.Linear(fan_in, fan_out)
            packed = PackedLinear(lin)
            tag = "packed by default" if fan_in * fan_out >= PACK_MIN_WEIGHTS else "not packed"
            cells = []
            for rows in (10, 40):
                x = torch.randn(1, rows, fan_in)
                t_mkl, t_packed = paired_medians(lambda x=x, f=lin: f(x), lambda x=x, f=packed: f(x), dev, 20, reps)
                cells.append(f"{rows} rows x{t_mkl / t_packed:.2f} ({t_mkl * 1e6:.0f} vs {t_packed * 1e6:.0f} us)")
            print(f"  {preset:<5} {name:<13} {fan_in:>4}x{fan_out:<4} {tag:<17} " + "   ".join(cells))


def time_decoder_step(reps: int) -> None:
    """Print one paper decoder step unpacked against packed, and its weights streamed once."""
    t = PRESETS["paper"]().transformer
    torch.manual_seed(0)
    tf = MDTTransformer(dim=t.dim, n_heads=t.n_heads, n_enc_layers=t.n_enc_layers, n_dec_layers=t.n_dec_layers,
                        mlp_ratio=t.mlp_ratio).eval()
    packed = packed_linears(tf)
    context = torch.randn(1, 3, t.dim)
    x_in = torch.randn(1, 10, 7)
    folded, mods = tf.prepare_decoding(context, torch.zeros(1))
    mods = [tuple(m) for m in mods]
    # what a prepared step reads: self-attention and MLP (cross-attention is folded, adaLN precomputed)
    weights = [lin.weight for blk in tf.decoder
               for lin in (blk.self_attn.qkv, blk.self_attn.proj, blk.mlp.fc1, blk.mlp.fc2)]
    mb = sum(w.numel() * w.element_size() for w in weights) / 1e6
    dev = torch.device("cpu")
    t_plain, t_packed = paired_medians(lambda: tf.decode_step(x_in, folded, mods),
                                       lambda: packed.decode_step(x_in, folded, mods), dev, 3, reps)
    stream = []
    for _ in range(reps):
        t0 = time.perf_counter()
        for w in weights:
            w.sum()
        stream.append(time.perf_counter() - t0)
    t_stream = sorted(stream)[len(stream) // 2]
    print(f"  paper decoder step, B=1 ({mb:.0f} MB of linear weights read per step): unpacked {t_plain * 1e3:.1f} ms "
          f"({mb / 1e3 / t_plain:.1f} GB/s), packed {t_packed * 1e3:.1f} ms ({mb / 1e3 / t_packed:.1f} GB/s): "
          f"x{t_plain / t_packed:.2f}; streaming the weights once {t_stream * 1e3:.1f} ms ({mb / 1e3 / t_stream:.1f} GB/s)")


def main() -> None:
    """Parse arguments, print the conditions, then both tables."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1)")
    ap.add_argument("--reps", type=int, default=31)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, load {load_average()}, "
          f"oneDNN {torch.backends.mkldnn.is_available()}, PACK_MIN_WEIGHTS {PACK_MIN_WEIGHTS}")
    with torch.no_grad():
        print("per layer, MKL time / packed time:")
        time_layers(args.reps)
        print("one decoder step:")
        time_decoder_step(args.reps)


if __name__ == "__main__":
    main()
