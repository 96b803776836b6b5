"""EDM preconditioning (Karras et al. 2022) of an action denoiser, and its training loss.

Shapes: x (B, T, A) action chunks, sigma (B,) one noise level per sample.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

# F_theta(c_in * x, c_noise) -> (B, T, A): the raw network, conditioned on c_noise (B,).
NetFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def _expand(sigma: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """Reshape sigma (B,) to broadcast against `like` (B, ...)."""
    return sigma.reshape(-1, *([1] * (like.ndim - 1))).to(like.dtype)


def edm_scalings(
    sigma: torch.Tensor, sigma_data: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(c_skip, c_out, c_in) for sigma (any shape), paper App. Eq. (preconditioning)."""
    var = sigma**2 + sigma_data**2
    c_skip = sigma_data**2 / var
    c_out = sigma * sigma_data / var.sqrt()
    c_in = 1.0 / var.sqrt()
    return c_skip, c_out, c_in


def edm_c_noise(sigma: torch.Tensor) -> torch.Tensor:
    """c_noise = ln(sigma) / 4 (paper App., preconditioning list), same shape as sigma."""
    return 0.25 * torch.log(sigma)


def edm_denoise(net: NetFn, x: torch.Tensor, sigma: torch.Tensor, sigma_data: float) -> torch.Tensor:
    """D(x; sigma) = c_skip x + c_out F(c_in x, c_noise); x (B, T, A), sigma (B,) -> (B, T, A)."""
    c_skip, c_out, c_in = (_expand(c, x) for c in edm_scalings(sigma, sigma_data))
    return c_skip * x + c_out * net(c_in * x, edm_c_noise(sigma))


def edm_loss(
    net: NetFn,
    x0: torch.Tensor,
    sigma: torch.Tensor,
    noise: torch.Tensor,
    sigma_data: float,
    reduction: str = "mean",
) -> torch.Tensor:
    """Score-matching loss in k-diffusion's F-target form; x0, noise (B, T, A), sigma (B,).

    mean((F(c_in x_noisy, c_noise) - (x0 - c_skip x_noisy) / c_out)^2) equals the paper's
    Eq. (SM loss) mean(lambda(sigma) ||D(x_noisy; sigma) - x0||^2) with the EDM weighting
    lambda(sigma) = 1 / c_out^2 = (sigma^2 + sigma_d^2) / (sigma sigma_d)^2, because
    D - x0 = c_out (F - target). Training on the F-target is what the authors' code does and is
    better conditioned (target has unit variance at every sigma).
    reduction "mean" -> scalar, "none" -> (B,) per-sample mean over (T, A).
    """
    c_skip, c_out, c_in = (_expand(c, x0) for c in edm_scalings(sigma, sigma_data))
    x_noisy = x0 + _expand(sigma, x0) * noise
    target = (x0 - c_skip * x_noisy) / c_out
    err = (net(c_in * x_noisy, edm_c_noise(sigma)) - target) ** 2
    per_sample = err.flatten(1).mean(1)
    if reduction == "none":
        return per_sample
    if reduction == "mean":
        return per_sample.mean()
    raise ValueError(f"reduction must be 'mean' or 'none', got {reduction!r}")


def edm_loss_weight(sigma: torch.Tensor, sigma_data: float) -> torch.Tensor:
    """lambda(sigma) = 1 / c_out^2, the weight that makes edm_loss the paper's D-space loss."""
    _, c_out, _ = edm_scalings(sigma, sigma_data)
    return 1.0 / c_out**2


__all__ = ["NetFn", "edm_scalings", "edm_c_noise", "edm_denoise", "edm_loss", "edm_loss_weight"]
