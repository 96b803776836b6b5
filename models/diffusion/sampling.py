"""Sampling-time sigma schedule and the DDIM sampler over an EDM denoiser.

Shapes: x (B, T, A); a denoiser maps (x (B, T, A), sigma (B,)) to D(x; sigma) (B, T, A).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

Denoiser = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def exponential_sigmas(
    n: int, sigma_min: float, sigma_max: float, device: torch.device | str | None = None
) -> torch.Tensor:
    """(n + 1,) sigmas: n log-linearly spaced from sigma_max down to sigma_min, then 0.

    The "exponential" schedule of the authors' code (paper Tab. hyperparameters: Time steps
    Exponential); n sigmas = n network evaluations.
    """
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    if not 0 < sigma_min <= sigma_max:
        raise ValueError(f"need 0 < sigma_min <= sigma_max, got {sigma_min}, {sigma_max}")
    if n == 1:
        logs = torch.tensor([math.log(sigma_max)], dtype=torch.float64)
    else:
        logs = torch.linspace(math.log(sigma_max), math.log(sigma_min), n, dtype=torch.float64)
    sig = torch.cat([logs.exp(), torch.zeros(1, dtype=torch.float64)])
    return sig.to(device=device, dtype=torch.float32)


@torch.no_grad()
def sample_ddim(denoiser: Denoiser, x: torch.Tensor, sigmas: torch.Tensor) -> torch.Tensor:
    """Run DDIM (= DPM-Solver-1) from x at sigmas[0] down to sigmas[-1]; x (B, T, A).

    x <- (s_next / s) x + (1 - s_next / s) D(x; s). The step to s_next = 0 returns D exactly.
    The caller passes x already scaled by sigmas[0] (x = sigma_max * N(0, I)).
    """
    b = x.shape[0]
    for i in range(len(sigmas) - 1):
        s, s_next = sigmas[i], sigmas[i + 1]
        denoised = denoiser(x, s.expand(b))
        ratio = s_next / s
        x = ratio * x + (1.0 - ratio) * denoised
    return x


__all__ = ["Denoiser", "exponential_sigmas", "sample_ddim"]
