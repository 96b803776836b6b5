"""EDM training and sampling of action chunks as a DiffusionConfig sets them.

The one place where MDT, MDT-V and Distill-D turn their diffusion section into noise levels, a
loss and a sampling loop (paper Tab. Distill-D: "the hyperparameters for Distill-D and MDT
regarding diffusion are the same"). The config is read at every call, not stored, so that an
evaluation may swap a policy's cfg.diffusion (EVAL_TIME_FIELDS) between calls.

Shapes: B batch, T action chunk, A action dim; a NetFn maps (c_in x (B, T, A), c_noise (B,))
to the raw network output F (B, T, A).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

from models.diffusion.config import DiffusionConfig
from models.diffusion.edm import NetFn, edm_c_noise, edm_denoise, edm_loss, edm_scalings
from models.diffusion.noise import sample_log_logistic
from models.diffusion.sampling import make_sigmas, sample_indexed
from models.sharding import per_sample

# prepare(c_noise (n,)) -> net_i(c_in x (B, T, A), i) -> F (B, T, A): a network that did the
# work depending on the noise level alone once per chunk, for the n levels of the schedule
PrepareFn = Callable[[torch.Tensor], Callable[[torch.Tensor, int], torch.Tensor]]


def training_sigmas(cfg: DiffusionConfig, n: int, device: torch.device | str | None = None) -> torch.Tensor:
    """n training noise levels (n,) from the truncated log-logistic density of cfg."""
    # loc = ln(sigma_data) (authors' loglogistic density); drawn on the CPU in float64
    return per_sample(lambda k, gen: sample_log_logistic(
        k, math.log(cfg.sigma_data), cfg.density_scale, cfg.sigma_min, cfg.sigma_max, device=device,
        generator=gen), n, "cpu")


def score_matching_loss(
    cfg: DiffusionConfig, net: NetFn, actions: torch.Tensor, sigma: torch.Tensor
) -> torch.Tensor:
    """Per-sample EDM loss (B,) of net on clean actions (B, T, A) noised to sigma (B,)."""
    def noise(k: int, gen: torch.Generator | None) -> torch.Tensor:
        if gen is None:  # one process: exactly the draw of torch's global generator
            return torch.randn_like(actions)
        return torch.randn((k, *actions.shape[1:]), generator=gen, device=actions.device, dtype=actions.dtype)

    return edm_loss(net, actions, sigma, per_sample(noise, actions.shape[0], actions.device),
                    cfg.sigma_data, reduction="none")


def sampling_sigmas(cfg: DiffusionConfig, device: torch.device | str | None = None) -> torch.Tensor:
    """(sampling_steps + 1,) sigmas of cfg's schedule, from start_sigma to sampling_sigma_min, then 0."""
    return make_sigmas(cfg.schedule, cfg.sampling_steps, cfg.sampling_sigma_min, cfg.start_sigma,
                       rho=cfg.karras_rho, device=device)


def _clipped(actions: torch.Tensor, clip: bool) -> torch.Tensor:
    """Sampled (normalised) chunks clamped to [-1, 1], or as sampled (MEAN_STD-normalised
    actions have no bound); the policy maps them back to the dataset's units."""
    return actions.clamp(-1.0, 1.0) if clip else actions


def sample_actions(cfg: DiffusionConfig, net: NetFn, noise: torch.Tensor,
                   sigmas: torch.Tensor | None = None, clip: bool = True) -> torch.Tensor:
    """Normalised action chunks (B, T, A), in [-1, 1] with `clip`, sampled from noise (B, T, A)
    ~ N(0, I) as cfg sets it."""
    host = None
    if sigmas is None:  # the schedule's floats known on the host: Heun and DPM++ branch on them
        cpu = sampling_sigmas(cfg, "cpu")
        sigmas, host = cpu.to(noise.device), cpu.tolist()
    b = noise.shape[0]

    def denoiser(x_t: torch.Tensor, i: int) -> torch.Tensor:
        return edm_denoise(net, x_t, sigmas[i].expand(b), cfg.sigma_data)

    return _clipped(sample_indexed(cfg.sampler, denoiser, noise * sigmas[0], sigmas, host), clip)


def sample_actions_prepared(cfg: DiffusionConfig, prepare: PrepareFn, noise: torch.Tensor,
                            sigmas: torch.Tensor | None = None, host: list[float] | None = None,
                            clip: bool = True) -> torch.Tensor:
    """`sample_actions` for a network that precomputes its per-noise-level work once per chunk.

    The EDM scalings of each level are computed once too; the steps and their arithmetic are
    the plain sampler's. A CUDA-graph caller passes its static `sigmas` and their `host` floats
    (the schedule read on the host beforehand, so nothing inside waits for the device).
    """
    if sigmas is None:
        cpu = sampling_sigmas(cfg, "cpu")
        sigmas, host = cpu.to(noise.device), cpu.tolist()
    levels = sigmas[:-1]  # the denoiser is never called at the final sigma = 0
    net_i = prepare(edm_c_noise(levels))
    c_skip, c_out, c_in = (c.reshape(-1, 1, 1, 1).to(noise.dtype) for c in edm_scalings(levels, cfg.sigma_data))

    def denoiser(x_t: torch.Tensor, i: int) -> torch.Tensor:
        return c_skip[i] * x_t + c_out[i] * net_i(c_in[i] * x_t, i)

    return _clipped(sample_indexed(cfg.sampler, denoiser, noise * sigmas[0], sigmas, host), clip)


__all__ = [
    "PrepareFn", "training_sigmas", "score_matching_loss", "sampling_sigmas", "sample_actions",
    "sample_actions_prepared",
]
