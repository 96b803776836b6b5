"""ResNet-18 in plain torch with GroupNorm, pooled to one token per image.

Shapes: images uint8 (B, H, W, 3) or normalised float (B, 3, H, W); output (B, out_dim).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from models.sharding import per_sample

# CLIP normalisation, as the authors' CALVIN transforms apply to every camera image
IMAGE_MEAN = (0.48145466, 0.4578275, 0.40821073)
IMAGE_STD = (0.26862954, 0.26130258, 0.27577711)


def preprocess_images(images: torch.Tensor, size: int | None = None) -> torch.Tensor:
    """uint8 (B, H, W, 3) -> normalised float (B, 3, size, size); float (B, 3, H, W) is resized only.

    Resizing happens only when the image size differs from `size`. The result may be in
    channels-last memory (free permute of HWC data), which the convolutions prefer on CPU.
    """
    if images.dtype == torch.uint8:
        if images.ndim != 4 or images.shape[-1] != 3:
            raise ValueError(f"uint8 images must be (B, H, W, 3), got {tuple(images.shape)}")
        std = torch.tensor(IMAGE_STD, device=images.device)
        mean = torch.tensor(IMAGE_MEAN, device=images.device)
        # (x / 255 - mean) / std as one multiply-add on the contiguous HWC data
        x = torch.addcmul(-mean / std, images.float(), 1.0 / (255.0 * std)).permute(0, 3, 1, 2)
    else:
        x = images.float()
        if x.ndim != 4 or x.shape[1] != 3:
            raise ValueError(f"float images must be (B, 3, H, W), got {tuple(x.shape)}")
    if size is not None and (x.shape[-2] != size or x.shape[-1] != size):
        x = F.interpolate(x, size=(size, size), mode="bilinear", align_corners=False, antialias=True)
    return x


def random_shift(images: torch.Tensor, pad: int) -> torch.Tensor:
    """DrQ random shift: replicate-pad by `pad`, crop back at a random integer offset per image.

    images (B, C, H, W) -> (B, C, H, W).
    """
    if pad <= 0:
        return images
    b, _, h, w = images.shape
    # replicate-pad is ~4x faster on contiguous NCHW than on channels-last memory
    padded = F.pad(images.contiguous(), (pad, pad, pad, pad), mode="replicate")
    offsets = shift_offsets(b, pad).tolist()
    # per-image slicing is several times faster on CPU than one gather with index tensors
    return torch.stack([padded[i, :, y : y + h, x : x + w] for i, (y, x) in enumerate(offsets)])


def shift_offsets(b: int, pad: int) -> torch.Tensor:
    """random_shift's per-image crop offsets (B, 2) as (y, x) in [0, 2 * pad] (CPU int64)."""
    return per_sample(lambda k, gen: torch.randint(0, 2 * pad + 1, (k, 2), generator=gen), b)


def shift_uint8(images: torch.Tensor, pad: int) -> torch.Tensor:
    """random_shift on raw uint8 (B, H, W, 3) images, before normalisation.

    The same random offsets and the same pixels, so preprocess_images(shift_uint8(x, pad))
    equals random_shift(preprocess_images(x), pad) bit for bit (normalising is per pixel), while
    moving a quarter of the bytes and leaving the normalised result in the channels-last memory
    the convolutions take (tests/test_fast_path.py; benchmarks/raw_shift.py times it).
    """
    if pad <= 0:
        return images
    if images.dtype != torch.uint8 or images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(f"shift_uint8 takes uint8 (B, H, W, 3) images, got {images.dtype} {tuple(images.shape)}")
    b, h, w, _ = images.shape
    off = shift_offsets(b, pad).to(images.device)
    # output pixel r of image i is padded row off_y + r, i.e. source row off_y + r - pad clamped
    # to the image (replicate padding); likewise for columns
    rows = (torch.arange(h, device=images.device) + off[:, :1] - pad).clamp_(0, h - 1)
    cols = (torch.arange(w, device=images.device) + off[:, 1:] - pad).clamp_(0, w - 1)
    # two row/column gathers per image: on a CPU, 2-3x faster than one batched gather with
    # broadcast index tensors, which indexes every pixel separately
    return torch.stack([images[i].index_select(0, rows[i]).index_select(1, cols[i]) for i in range(b)])


def group_norm(channels: int) -> nn.GroupNorm:
    """GroupNorm with C // 16 groups (at least 1), the authors' BatchNorm replacement."""
    return nn.GroupNorm(max(1, channels // 16), channels)


class BasicBlock(nn.Module):
    """ResNet basic block (two 3x3 convs) with GroupNorm."""

    def __init__(self, in_ch: int, out_ch: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, out_ch, 3, stride, 1, bias=False)
        self.norm1 = group_norm(out_ch)
        self.conv2 = nn.Conv2d(out_ch, out_ch, 3, 1, 1, bias=False)
        self.norm2 = group_norm(out_ch)
        self.down: nn.Module = nn.Identity()
        if stride != 1 or in_ch != out_ch:
            self.down = nn.Sequential(nn.Conv2d(in_ch, out_ch, 1, stride, bias=False), group_norm(out_ch))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C_in, H, W) -> (B, C_out, H / stride, W / stride)."""
        y = F.relu(self.norm1(self.conv1(x)), inplace=True)
        y = self.norm2(self.conv2(y))
        return F.relu(y + self.down(x), inplace=True)


class SpatialSoftmax(nn.Module):
    """Per-channel spatial softmax -> expected (x, y) keypoint per channel (Levine et al.)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C, H, W) -> (B, 2C) expected image coordinates in [-1, 1]."""
        b, c, h, w = x.shape
        attn = torch.softmax(x.flatten(2), dim=-1).view(b, c, h, w)
        ys = torch.linspace(-1.0, 1.0, h, device=x.device, dtype=x.dtype)
        xs = torch.linspace(-1.0, 1.0, w, device=x.device, dtype=x.dtype)
        ex = (attn.sum(2) * xs).sum(-1)
        ey = (attn.sum(3) * ys).sum(-1)
        return torch.cat([ex, ey], dim=1)


class ResNet18(nn.Module):
    """ResNet-18 (GroupNorm, no pretrained weights) -> pooled -> Linear: one token per image."""

    def __init__(
        self,
        out_dim: int = 512,
        base_width: int = 64,
        pooling: str = "spatial_softmax",
        image_size: int | None = None,
        channels_last: bool = True,
    ) -> None:
        super().__init__()
        if pooling not in ("spatial_softmax", "avg"):
            raise ValueError(f"pooling must be 'spatial_softmax' or 'avg', got {pooling!r}")
        self.image_size = image_size
        w = base_width
        self.stem = nn.Sequential(
            nn.Conv2d(3, w, 7, 2, 3, bias=False), group_norm(w), nn.ReLU(inplace=True),
            nn.MaxPool2d(3, 2, 1),
        )
        widths = (w, 2 * w, 4 * w, 8 * w)
        layers, in_ch = [], w
        for i, ch in enumerate(widths):
            stride = 1 if i == 0 else 2
            layers += [BasicBlock(in_ch, ch, stride), BasicBlock(ch, ch, 1)]
            in_ch = ch
        self.layers = nn.Sequential(*layers)
        # paper: spatial softmax (2 coordinates per channel); authors' code: global average pool
        self.pool: nn.Module = SpatialSoftmax() if pooling == "spatial_softmax" else nn.Sequential(
            nn.AdaptiveAvgPool2d(1), nn.Flatten(1)
        )
        feat = 2 * in_ch if pooling == "spatial_softmax" else in_ch
        self.head = nn.Linear(feat, out_dim)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        for m in self.modules():
            # zero the last norm of each residual branch so blocks start as identity (stabler)
            if isinstance(m, BasicBlock):
                nn.init.zeros_(m.norm2.weight)
        # channels-last weights and activations: faster mkldnn convolutions on CPU
        # (FastPathConfig.channels_last; False keeps plain NCHW memory)
        self.memory_format = torch.channels_last if channels_last else torch.contiguous_format
        self.to(memory_format=self.memory_format)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 (B, H, W, 3) or float (B, 3, H, W) -> (B, out_dim)."""
        x = preprocess_images(images, self.image_size) if images.dtype == torch.uint8 else images
        x = x.contiguous(memory_format=self.memory_format)
        return self.head(self.pool(self.layers(self.stem(x))))


__all__ = ["IMAGE_MEAN", "IMAGE_STD", "preprocess_images", "random_shift", "shift_uint8", "ResNet18"]
