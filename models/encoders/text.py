"""Built-in frozen offline language encoder: hashed bag of words and bigrams.

No downloads are possible here, so instead of CLIP text this embeds an instruction as the
L2-normalised mean of fixed random vectors looked up by a stable hash of its lowercased
unigrams and bigrams. It has no trainable parameters and is deterministic across processes.
"""

from __future__ import annotations

import re
import zlib

import torch
from torch import nn

_TOKEN = re.compile(r"[a-z0-9]+")


def instruction_features(text: str) -> list[str]:
    """Lowercased word unigrams and bigrams of an instruction."""
    words = _TOKEN.findall(text.lower())
    return words + [f"{a} {b}" for a, b in zip(words, words[1:], strict=False)]


class HashedTextEncoder(nn.Module):
    """list of B sentences -> (B, dim) unit vectors; each sentence is embedded once (cached)."""

    def __init__(self, dim: int = 512, n_buckets: int = 8192, seed: int = 0) -> None:
        super().__init__()
        self.dim = dim
        self.n_buckets = n_buckets
        gen = torch.Generator().manual_seed(seed)
        table = torch.randn(n_buckets, dim, generator=gen) / dim**0.5
        # not persistent: rebuilt from the seed, so checkpoints don't carry a 16 MB table
        self.register_buffer("table", table, persistent=False)
        self._cache: dict[str, torch.Tensor] = {}

    def _embed_one(self, text: str) -> torch.Tensor:
        """One sentence -> (dim,) on the table's device."""
        feats = instruction_features(text)
        if not feats:
            return torch.zeros(self.dim, device=self.table.device)
        idx = torch.tensor(
            [zlib.crc32(f.encode("utf-8")) % self.n_buckets for f in feats], device=self.table.device
        )
        v = self.table[idx].mean(0)
        return v / v.norm().clamp_min(1e-8)

    @torch.no_grad()
    def forward(self, texts: list[str]) -> torch.Tensor:
        """B sentences -> (B, dim) float32."""
        out = []
        for t in texts:
            v = self._cache.get(t)
            if v is None or v.device != self.table.device:
                v = self._embed_one(t)
                self._cache[t] = v
            out.append(v)
        return torch.stack(out) if out else torch.zeros(0, self.dim, device=self.table.device)

    def clear_cache(self) -> None:
        """Drop cached sentence embeddings."""
        self._cache.clear()


__all__ = ["instruction_features", "HashedTextEncoder"]
