"""Goal-image encoder: a trainable ResNet-18 (the paper's "MDT + Goal ResNets" variant).

It stands in for the frozen CLIP ViT-B/16 image encoder, which cannot be downloaded here.
Output is the goal vector (B, goal_dim); the goal-token MLP lives in the MDT transformer.
"""

from __future__ import annotations

import torch
from torch import nn

from models.encoders.resnet import ResNet18


class GoalImageEncoder(nn.Module):
    """Goal image uint8 (B, H, W, 3) or float (B, 3, H, W) -> goal vector (B, goal_dim)."""

    def __init__(
        self,
        goal_dim: int = 512,
        base_width: int = 64,
        pooling: str = "spatial_softmax",
        image_size: int | None = None,
        channels_last: bool = True,
    ) -> None:
        super().__init__()
        self.net = ResNet18(out_dim=goal_dim, base_width=base_width, pooling=pooling, image_size=image_size,
                            channels_last=channels_last)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """(B, H, W, 3) uint8 or (B, 3, H, W) float -> (B, goal_dim)."""
        return self.net(images)


__all__ = ["GoalImageEncoder"]
