"""Contrastive Latent Alignment: symmetric InfoNCE between goal-modality state embeddings.

Under data parallelism (a torch.distributed process group of several ranks) the embeddings of
every rank are gathered, with gradients, before the loss, so each rank computes the InfoNCE of
the whole global batch (all its negatives, as the authors' `use_distributed_clip`): the loss is
the one a single process computes on that batch. Without a process group nothing changes.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


def symmetric_info_nce(z_img: torch.Tensor, z_lang: torch.Tensor, logit_scale: torch.Tensor) -> torch.Tensor:
    """Paper Eq. (clip loss): z_img, z_lang (B, E), positives on the diagonal -> scalar.

    Cosine similarities (L2-normalised features) times exp(logit_scale) = 1 / temperature;
    mean of the image->language and language->image cross-entropies.
    """
    a = F.normalize(z_img, dim=-1)
    b = F.normalize(z_lang, dim=-1)
    logits = logit_scale.exp() * a @ b.t()
    labels = torch.arange(a.shape[0], device=a.device)
    return 0.5 * (F.cross_entropy(logits, labels) + F.cross_entropy(logits.t(), labels))


def world_size() -> int:
    """Ranks of the default torch.distributed process group (1 without one)."""
    dist = torch.distributed
    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1


class _GatherRows(torch.autograd.Function):
    """All-gather (B, E) from every rank to (world * B, E) in rank order, with gradients.

    Every rank computes the same loss on the gathered rows, so the gradient of a rank's own rows
    is the sum over ranks of the gradients of that slice (an all-reduce, which every backend has,
    gloo included); data-parallel averaging over the ranks then gives exactly the single-process
    gradient.
    """

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:
        dist = torch.distributed
        parts = [torch.empty_like(x) for _ in range(dist.get_world_size())]
        dist.all_gather(parts, x.contiguous())
        ctx.rank, ctx.rows = dist.get_rank(), x.shape[0]
        return torch.cat(parts)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        grad = grad.contiguous().clone()
        torch.distributed.all_reduce(grad)
        return grad[ctx.rank * ctx.rows:(ctx.rank + 1) * ctx.rows]


def gather_rows(x: torch.Tensor) -> torch.Tensor:
    """Every rank's rows (equal counts) concatenated in rank order, differentiably; `x` alone
    without a process group of more than one rank."""
    return _GatherRows.apply(x) if world_size() > 1 else x


class CLAHead(nn.Module):
    """Holds the learnable logit scale (init ln(1 / 0.07)) and computes the CLA loss.

    `distributed_negatives`: under data parallelism, gather the embeddings of all ranks first
    (global negatives); off, each rank contrasts its own rows only.
    """

    def __init__(self, init_temperature: float = 0.07, distributed_negatives: bool = True) -> None:
        super().__init__()
        self.logit_scale = nn.Parameter(torch.tensor(math.log(1.0 / init_temperature)))
        self.distributed_negatives = distributed_negatives

    def forward(self, z_img: torch.Tensor, z_lang: torch.Tensor) -> torch.Tensor:
        """Image-goal and language-goal state embeddings (B, E) -> scalar loss."""
        if self.distributed_negatives:
            z_img, z_lang = gather_rows(z_img), gather_rows(z_lang)
        return symmetric_info_nce(z_img, z_lang, self.logit_scale)


__all__ = ["symmetric_info_nce", "gather_rows", "world_size", "CLAHead"]
