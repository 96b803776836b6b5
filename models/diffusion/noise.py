"""Training noise-level density: a log-logistic truncated to [sigma_min, sigma_max].

ln(sigma) ~ Logistic(loc, scale); the authors use loc = ln(sigma_data) = ln(0.5), scale 0.5,
truncated to [0.001, 80] (paper App.: "truncated Log-Logistic Distribution").
"""

from __future__ import annotations

import math

import torch


def log_logistic_cdf(
    sigma: torch.Tensor, loc: float, scale: float, min_value: float, max_value: float
) -> torch.Tensor:
    """CDF of the truncated log-logistic at sigma (any shape); 0 below min, 1 above max."""
    s = sigma.to(torch.float64).clamp(min_value, max_value)
    lo, hi = _untruncated_cdf_bounds(loc, scale, min_value, max_value)
    raw = torch.sigmoid((torch.log(s) - loc) / scale)
    return ((raw - lo) / (hi - lo)).to(sigma.dtype if sigma.is_floating_point() else torch.float64)


def log_logistic_pdf(
    sigma: torch.Tensor, loc: float, scale: float, min_value: float, max_value: float
) -> torch.Tensor:
    """Density in sigma of the truncated log-logistic (any shape); 0 outside [min, max]."""
    s = sigma.to(torch.float64)
    lo, hi = _untruncated_cdf_bounds(loc, scale, min_value, max_value)
    z = (torch.log(s.clamp_min(1e-300)) - loc) / scale
    # logistic density of ln(sigma), times d ln(sigma) / d sigma = 1 / sigma
    dens = torch.sigmoid(z) * torch.sigmoid(-z) / (scale * s.clamp_min(1e-300)) / (hi - lo)
    inside = (s >= min_value) & (s <= max_value)
    return torch.where(inside, dens, torch.zeros_like(dens)).to(
        sigma.dtype if sigma.is_floating_point() else torch.float64
    )


def _untruncated_cdf_bounds(
    loc: float, scale: float, min_value: float, max_value: float
) -> tuple[float, float]:
    """Untruncated CDF values at the truncation bounds (the mass kept)."""
    lo = 1.0 / (1.0 + math.exp(-(math.log(min_value) - loc) / scale))
    hi = 1.0 / (1.0 + math.exp(-(math.log(max_value) - loc) / scale))
    return lo, hi


def sample_log_logistic(
    shape: tuple[int, ...] | int,
    loc: float,
    scale: float,
    min_value: float,
    max_value: float,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Draw sigmas of `shape` by inverse-CDF sampling in float64 (exactly inside the bounds)."""
    shape = (shape,) if isinstance(shape, int) else tuple(shape)
    lo, hi = _untruncated_cdf_bounds(loc, scale, min_value, max_value)
    # float64: in float32 the logit of u near hi = sigmoid(20) ~ 1 - 2e-9 would round to 1 -> inf
    u = torch.rand(shape, dtype=torch.float64, generator=generator, device="cpu")
    u = u * (hi - lo) + lo
    sigma = torch.exp(loc + scale * torch.logit(u)).clamp(min_value, max_value)
    return sigma.to(device=device, dtype=dtype)


__all__ = ["log_logistic_cdf", "log_logistic_pdf", "sample_log_logistic"]
