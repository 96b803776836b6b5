"""Masked Generative Foresight: a ViT decoder that reconstructs masked patches of a future image.

Shapes: latent (B, N, D) encoder output; image (B, 3, S, S) normalised float future static image;
P = (S / p)^2 patches of p * p * 3 values.
"""

from __future__ import annotations

import torch
from torch import nn

from models.encoders.resnet import preprocess_images
from models.mdt.config import MGFConfig
from models.mdt.transformer import Block
from models.policy import TrainBatch, part_means
from models.sharding import per_sample


def patchify(images: torch.Tensor, patch: int) -> torch.Tensor:
    """(B, 3, S, S) -> (B, P, p * p * 3), patches in row-major order."""
    b, c, h, w = images.shape
    x = images.reshape(b, c, h // patch, patch, w // patch, patch)
    return x.permute(0, 2, 4, 3, 5, 1).reshape(b, (h // patch) * (w // patch), patch * patch * c)


def sincos_pos_embed_2d(dim: int, grid: int) -> torch.Tensor:
    """Fixed 2-D sin-cos position embedding (MAE) -> (grid * grid, dim)."""
    if dim % 4 != 0:
        raise ValueError(f"sin-cos 2-D embedding needs dim divisible by 4, got {dim}")

    def one_d(d: int, pos: torch.Tensor) -> torch.Tensor:
        omega = 1.0 / 10000 ** (torch.arange(d // 2, dtype=torch.float64) / (d / 2.0))
        out = pos.reshape(-1, 1) * omega[None]
        return torch.cat([torch.sin(out), torch.cos(out)], dim=1)

    coords = torch.arange(grid, dtype=torch.float64)
    gy, gx = torch.meshgrid(coords, coords, indexing="ij")
    return torch.cat([one_d(dim // 2, gy), one_d(dim // 2, gx)], dim=1).float()


def masked_patch_loss(
    pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, norm_pixel_loss: bool, reduction: str = "mean"
) -> torch.Tensor:
    """Paper Eq. (mgf loss): squared error on masked patches only.

    pred, target (B, P, p*p*3); mask (B, P) with 1 = masked. Per-patch MSE is averaged over the
    masked patches (MAE / authors); the paper's 1/N_patch normalisation differs only by the
    constant mask ratio, absorbed in the weight alpha. With norm_pixel_loss each target patch is
    standardised by its own mean and variance (MAE; paper Tab. MGF "Norm Pixel Loss True").
    reduction "mean" -> scalar over all masked patches; "none" -> (B,) per sample.
    """
    if norm_pixel_loss:
        # unbiased per-patch variance as MAE; written out because torch.var is slow on CPU
        centered = target - target.mean(dim=-1, keepdim=True)
        var = centered.pow(2).sum(dim=-1, keepdim=True) / max(1, target.shape[-1] - 1)
        target = centered * torch.rsqrt(var + 1e-6)
    per_patch = ((pred - target) ** 2).mean(dim=-1)  # (B, P)
    mask = mask.to(per_patch.dtype)
    if reduction == "none":
        return (per_patch * mask).sum(1) / mask.sum(1).clamp_min(1.0)
    if reduction == "mean":
        return (per_patch * mask).sum() / mask.sum().clamp_min(1.0)
    raise ValueError(f"reduction must be 'mean' or 'none', got {reduction!r}")


class MGFHead(nn.Module):
    """ViT decoder: [projected latent tokens, future patches with mask tokens] -> patches."""

    def __init__(
        self,
        latent_dim: int = 512,
        image_size: int = 112,
        patch_size: int = 16,
        dim: int = 192,
        n_layers: int = 6,
        n_heads: int = 8,
        mlp_ratio: int = 4,
        mask_ratio: float = 0.75,
        norm_pixel_loss: bool = True,
    ) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.mask_ratio = mask_ratio
        self.norm_pixel_loss = norm_pixel_loss
        grid = image_size // patch_size
        self.n_patches = grid * grid
        patch_dim = patch_size * patch_size * 3
        self.latent_proj = nn.Linear(latent_dim, dim)  # encoder width -> decoder width
        self.patch_embed = nn.Linear(patch_dim, dim)
        self.mask_token = nn.Parameter(torch.zeros(1, 1, dim))
        # learned type embedding telling latent tokens from patch tokens
        self.latent_type = nn.Parameter(torch.zeros(1, 1, dim))
        self.register_buffer("pos", sincos_pos_embed_2d(dim, grid)[None], persistent=False)
        self.blocks = nn.ModuleList(Block(dim, n_heads, mlp_ratio, mlp_bias=True) for _ in range(n_layers))
        self.ln = nn.LayerNorm(dim)
        self.out = nn.Linear(dim, patch_dim)
        for m in self.modules():
            if isinstance(m, nn.Linear):  # MAE / authors: Xavier-uniform linears
                nn.init.xavier_uniform_(m.weight)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        nn.init.normal_(self.mask_token, std=0.02)
        nn.init.normal_(self.latent_type, std=0.02)

    def random_mask(self, b: int, device: torch.device) -> torch.Tensor:
        """(B, P) bool, True = masked; exactly round(P * mask_ratio) per sample (at least 1)."""
        n_mask = max(1, min(self.n_patches, round(self.n_patches * self.mask_ratio)))
        u = per_sample(lambda k, gen: torch.rand(k, self.n_patches, device=device, generator=gen), b, device)
        ranks = u.argsort(dim=1).argsort(dim=1)
        return ranks < n_mask

    def reconstruct(
        self, latent: torch.Tensor, images: torch.Tensor, mask: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """latent (B, N, D), images (B, 3, S, S) -> (pred, target patches (B, P, p*p*3), mask (B, P))."""
        target = patchify(images, self.patch_size)
        b = target.shape[0]
        if mask is None:
            mask = self.random_mask(b, target.device)
        tok = self.patch_embed(target)
        tok = torch.where(mask[..., None], self.mask_token.to(tok.dtype).expand_as(tok), tok) + self.pos
        lat = self.latent_proj(latent) + self.latent_type
        x = torch.cat([lat, tok], dim=1)
        for blk in self.blocks:
            x = blk(x)
        pred = self.out(self.ln(x[:, lat.shape[1]:]))
        return pred, target, mask

    def forward(
        self, latent: torch.Tensor, images: torch.Tensor, reduction: str = "mean"
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """latent (B, N, D), future images (B, 3, S, S) -> (loss, mask (B, P) True = masked)."""
        pred, target, mask = self.reconstruct(latent, images)
        return masked_patch_loss(pred, target, mask, self.norm_pixel_loss, reduction), mask


def build_mgf_head(latent_dim: int, cfg: MGFConfig) -> MGFHead | None:
    """The head that cfg describes over encoder tokens of width latent_dim; None when disabled."""
    if not cfg.enabled:
        return None
    return MGFHead(latent_dim, cfg.image_size, cfg.patch_size, cfg.dim, cfg.n_layers, cfg.n_heads,
                   cfg.mlp_ratio, cfg.mask_ratio, cfg.norm_pixel_loss)


def mgf_part_losses(head: MGFHead, latent: torch.Tensor, parts: list[TrainBatch], image_size: int) -> torch.Tensor:
    """L_MGF per part (n_parts,): each window's future static image from its encoder output.

    latent (n, N, D) holds the windows of `parts` concatenated in order (n = all their windows).
    """
    future = torch.cat([p.future_rgb_static for p in parts]).to(latent.device)
    per_sample, _ = head(latent, preprocess_images(future, image_size), reduction="none")
    return part_means(per_sample, [p.actions.shape[0] for p in parts])


__all__ = [
    "patchify", "sincos_pos_embed_2d", "masked_patch_loss", "MGFHead", "build_mgf_head", "mgf_part_losses",
]
