"""Randomly initialised full-size CLIP towers written with save_pretrained, for timing only.

No CLIP weights can be downloaded here, so the paper_clip benchmarks time same-size random
models: the vision tower at ViT-B/16 (transformers' `CLIPVisionConfig` defaults with patch 16,
224 px, width 768, 12 layers) and the text tower at ViT-B/32's text size (`CLIPTextConfig`
defaults: width 512, 12 layers, 49,408 tokens), both with a 512-d projection. The cost of a
forward pass does not depend on the weights' values, so the timings are those of real CLIP.
The tokenizer is a tiny BPE vocabulary (single characters); its ids are valid rows of the
full-size embedding table.

Needs `transformers` (pyproject extra `clip`); the directories are cached under
`$MDT_BENCH_CACHE` (default `~/.cache/mdt_platform/bench_clip`) and reused.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

VOCAB_CHARS = "abcdefghijklmnopqrstuvwxyz0123456789"


def cache_root() -> Path:
    """Where the random CLIP directories are kept between runs."""
    default = Path.home() / ".cache" / "mdt_platform" / "bench_clip"
    return Path(os.environ.get("MDT_BENCH_CACHE", str(default)))


def write_tokenizer(d: Path) -> int:
    """A tiny CLIP BPE vocabulary (characters and a few merges) in `d`; returns its size."""
    chars = list(VOCAB_CHARS)
    vocab: dict[str, int] = {}
    for token in chars + [c + "</w>" for c in chars] + ["th", "the</w>", "<|startoftext|>", "<|endoftext|>"]:
        vocab[token] = len(vocab)
    (d / "vocab.json").write_text(json.dumps(vocab))
    (d / "merges.txt").write_text("#version: 0.2\nt h\nth e</w>\n")
    return len(vocab)


def random_clip_dirs(root: Path | None = None) -> tuple[str, str]:
    """(vision dir, text dir): random full-size CLIP ViT-B/16 image and ViT-B/32 text towers."""
    import torch
    from transformers import (
        CLIPTextConfig,
        CLIPTextModelWithProjection,
        CLIPTokenizer,
        CLIPVisionConfig,
        CLIPVisionModelWithProjection,
    )

    root = Path(root) if root is not None else cache_root()
    vision, text = root / "vit_b16_vision", root / "vit_b32_text"
    if not (vision / "config.json").is_file():
        vision.mkdir(parents=True, exist_ok=True)
        torch.manual_seed(0)
        cfg = CLIPVisionConfig(patch_size=16, image_size=224, projection_dim=512)
        CLIPVisionModelWithProjection(cfg).save_pretrained(vision)
    if not (text / "config.json").is_file():
        text.mkdir(parents=True, exist_ok=True)
        n = write_tokenizer(text)
        torch.manual_seed(0)
        cfg = CLIPTextConfig(projection_dim=512, bos_token_id=n - 2, eos_token_id=n - 1, pad_token_id=n - 1)
        CLIPTextModelWithProjection(cfg).save_pretrained(text)
        CLIPTokenizer(str(text / "vocab.json"), str(text / "merges.txt")).save_pretrained(text)
    return str(vision), str(text)


__all__ = ["cache_root", "write_tokenizer", "random_clip_dirs"]
