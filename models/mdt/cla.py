"""Contrastive Latent Alignment: symmetric InfoNCE between goal-modality state embeddings."""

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


class CLAHead(nn.Module):
    """Holds the learnable logit scale (init ln(1 / 0.07)) and computes the CLA loss."""

    def __init__(self, init_temperature: float = 0.07) -> None:
        super().__init__()
        self.logit_scale = nn.Parameter(torch.tensor(math.log(1.0 / init_temperature)))

    def forward(self, z_img: torch.Tensor, z_lang: torch.Tensor) -> torch.Tensor:
        """Image-goal and language-goal state embeddings (B, E) -> scalar loss."""
        return symmetric_info_nce(z_img, z_lang, self.logit_scale)


__all__ = ["symmetric_info_nce", "CLAHead"]
