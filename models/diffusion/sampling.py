"""Sampling-time sigma schedules and deterministic ODE samplers over an EDM denoiser.

Every sampler integrates the probability-flow ODE dx/dsigma = (x - D(x; sigma)) / sigma
(Karras et al. 2022, Eq. 3 with sigma(t) = t, the paper's Eq. (karras ODE) with beta_t = 0)
from sigmas[0] down to sigmas[-1]. Schedules end with an appended 0, and the last step to
sigma = 0 returns D(x; sigma_last) for every sampler.

Shapes: x (B, T, A); a denoiser maps (x (B, T, A), sigma (B,)) to D(x; sigma) (B, T, A);
sigmas (n + 1,) decreasing. The caller passes x already scaled by sigmas[0]. Each sampler is
written once over an indexed denoiser (x, i) -> D(x; sigmas[i]) (`sample_indexed`), which lets a
network precompute what depends on the noise level alone; branches read the schedule from the
host once, so no step waits for the device.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

Denoiser = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
Sampler = Callable[[Denoiser, torch.Tensor, torch.Tensor], torch.Tensor]


def _check_range(n: int, sigma_min: float, sigma_max: float) -> None:
    """Shared argument checks of the schedules."""
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    if not 0 < sigma_min <= sigma_max:
        raise ValueError(f"need 0 < sigma_min <= sigma_max, got {sigma_min}, {sigma_max}")


def _append_zero(sig: torch.Tensor, device, dtype: torch.dtype) -> torch.Tensor:
    """sig (n,) float64 -> (n + 1,) with a final 0, on device in dtype."""
    return torch.cat([sig, sig.new_zeros(1)]).to(device=device, dtype=dtype)


def exponential_sigmas(
    n: int,
    sigma_min: float,
    sigma_max: float,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """(n + 1,) sigmas: n log-linearly spaced from sigma_max down to sigma_min, then 0.

    The "exponential" schedule of the authors' code (paper Tab. hyperparameters: Time steps
    Exponential); n sigmas = n network evaluations for DDIM. n = 1 gives [sigma_max, 0].
    """
    _check_range(n, sigma_min, sigma_max)
    if n == 1:
        logs = torch.tensor([math.log(sigma_max)], dtype=torch.float64)
    else:
        logs = torch.linspace(math.log(sigma_max), math.log(sigma_min), n, dtype=torch.float64)
    return _append_zero(logs.exp(), device, dtype)


def karras_sigmas(
    n: int,
    sigma_min: float,
    sigma_max: float,
    rho: float = 7.0,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """(n + 1,) sigmas of Karras et al. 2022 Eq. 5, then 0.

    sigma_i = (sigma_max^(1/rho) + i / (n - 1) (sigma_min^(1/rho) - sigma_max^(1/rho)))^rho;
    rho = 7 is EDM's choice (k-diffusion get_sigmas_karras). n = 1 gives [sigma_max, 0].
    """
    _check_range(n, sigma_min, sigma_max)
    if rho <= 0:
        raise ValueError(f"rho must be > 0, got {rho}")
    ramp = torch.linspace(0.0, 1.0, n, dtype=torch.float64) if n > 1 else torch.zeros(1, dtype=torch.float64)
    lo, hi = sigma_min ** (1.0 / rho), sigma_max ** (1.0 / rho)
    return _append_zero((hi + ramp * (lo - hi)) ** rho, device, dtype)


SCHEDULES = ("exponential", "karras")


def make_sigmas(
    schedule: str,
    n: int,
    sigma_min: float,
    sigma_max: float,
    rho: float = 7.0,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """(n + 1,) sigmas of the named schedule ('exponential' or 'karras'; rho: karras only)."""
    if schedule == "exponential":
        return exponential_sigmas(n, sigma_min, sigma_max, device=device, dtype=dtype)
    if schedule == "karras":
        return karras_sigmas(n, sigma_min, sigma_max, rho, device=device, dtype=dtype)
    raise ValueError(f"unknown schedule {schedule!r}; valid: {', '.join(SCHEDULES)}")


IndexedDenoiser = Callable[[torch.Tensor, int], torch.Tensor]  # (x, i) -> D(x; sigmas[i])


def _indexed(denoiser: Denoiser, sigmas: torch.Tensor, b: int) -> IndexedDenoiser:
    """A (x, sigma (B,)) denoiser called as (x, i): sigma = sigmas[i] for every row."""
    return lambda x, i: denoiser(x, sigmas[i].expand(b))


def _host(sigmas: torch.Tensor) -> list[float]:
    """The schedule as Python floats, read once per chunk: the samplers branch on these, so a
    sampling loop never waits for the device between steps (and can be captured as a graph)."""
    return sigmas.detach().cpu().tolist()


@torch.no_grad()
def ddim_indexed(
    den: IndexedDenoiser, x: torch.Tensor, sigmas: torch.Tensor, host: list[float] | None = None
) -> torch.Tensor:
    """DDIM over an indexed denoiser (see sample_ddim)."""
    for i in range(len(sigmas) - 1):
        denoised = den(x, i)
        ratio = sigmas[i + 1] / sigmas[i]
        x = ratio * x + (1.0 - ratio) * denoised
    return x


@torch.no_grad()
def euler_indexed(
    den: IndexedDenoiser, x: torch.Tensor, sigmas: torch.Tensor, host: list[float] | None = None
) -> torch.Tensor:
    """Euler over an indexed denoiser (see sample_euler)."""
    for i in range(len(sigmas) - 1):
        s, s_next = sigmas[i], sigmas[i + 1]
        d = (x - den(x, i)) / s
        x = x + (s_next - s) * d
    return x


@torch.no_grad()
def heun_indexed(
    den: IndexedDenoiser, x: torch.Tensor, sigmas: torch.Tensor, host: list[float] | None = None
) -> torch.Tensor:
    """Heun over an indexed denoiser (see sample_heun); `host`: sigmas as floats (read if None)."""
    host = _host(sigmas) if host is None else host
    for i in range(len(sigmas) - 1):
        s, s_next = sigmas[i], sigmas[i + 1]
        d = (x - den(x, i)) / s
        x_next = x + (s_next - s) * d
        if host[i + 1] > 0:
            d_next = (x_next - den(x_next, i + 1)) / s_next
            x_next = x + (s_next - s) * 0.5 * (d + d_next)
        x = x_next
    return x


@torch.no_grad()
def dpmpp_2m_indexed(
    den: IndexedDenoiser, x: torch.Tensor, sigmas: torch.Tensor, host: list[float] | None = None
) -> torch.Tensor:
    """DPM-Solver++(2M) over an indexed denoiser (see sample_dpmpp_2m); `host` as in heun_indexed."""
    host = _host(sigmas) if host is None else host
    old_denoised: torch.Tensor | None = None
    h_last: torch.Tensor | None = None
    for i in range(len(sigmas) - 1):
        s, s_next = sigmas[i], sigmas[i + 1]
        denoised = den(x, i)
        if host[i + 1] == 0:
            x = denoised
            break
        h = torch.log(s) - torch.log(s_next)  # t_next - t with t = -log(sigma)
        if old_denoised is None:
            d_used = denoised
        else:
            r = h_last / h
            d_used = (1 + 1 / (2 * r)) * denoised - (1 / (2 * r)) * old_denoised
        # x <- (s_next / s) x - expm1(-h) D', the DPM-Solver++ data-prediction update
        x = (s_next / s) * x - torch.expm1(-h) * d_used
        old_denoised, h_last = denoised, h
    return x


@torch.no_grad()
def sample_ddim(denoiser: Denoiser, x: torch.Tensor, sigmas: torch.Tensor) -> torch.Tensor:
    """DDIM (= DPM-Solver-1, paper Alg. DDIM sampler) from sigmas[0] to sigmas[-1]; x (B, T, A).

    x <- (s_next / s) x + (1 - s_next / s) D(x; s): exact in log-sigma when D is constant.
    One denoiser call per step; the step to s_next = 0 returns D exactly.
    """
    return ddim_indexed(_indexed(denoiser, sigmas, x.shape[0]), x, sigmas)


@torch.no_grad()
def sample_euler(denoiser: Denoiser, x: torch.Tensor, sigmas: torch.Tensor) -> torch.Tensor:
    """Euler in sigma (EDM Alg. 1 without the correction): x <- x + (s_next - s) (x - D) / s.

    One denoiser call per step; the step to s_next = 0 returns D (up to rounding).
    """
    return euler_indexed(_indexed(denoiser, sigmas, x.shape[0]), x, sigmas)


@torch.no_grad()
def sample_heun(denoiser: Denoiser, x: torch.Tensor, sigmas: torch.Tensor) -> torch.Tensor:
    """Heun's 2nd-order method, EDM Alg. 1 deterministic (S_churn = 0).

    Each step is an Euler step plus the trapezoidal correction with the slope at s_next,
    except the last step to s_next = 0 (the slope is undefined there): 2 n - 1 denoiser calls
    for n steps ending at 0.
    """
    return heun_indexed(_indexed(denoiser, sigmas, x.shape[0]), x, sigmas)


@torch.no_grad()
def sample_dpmpp_2m(denoiser: Denoiser, x: torch.Tensor, sigmas: torch.Tensor) -> torch.Tensor:
    """DPM-Solver++(2M) (Lu et al. 2022), in k-diffusion's sample_dpmpp_2m form.

    A multistep 2nd-order solver in t = -log(sigma): the first step is DDIM; later steps
    extrapolate D linearly from the current and previous denoised outputs,
    D' = (1 + 1 / 2r) D_i - (1 / 2r) D_{i-1} with r = h_last / h. The step to 0 uses D_i alone
    (k-diffusion does the same), so it returns D exactly. One denoiser call per step.
    """
    return dpmpp_2m_indexed(_indexed(denoiser, sigmas, x.shape[0]), x, sigmas)


SAMPLERS: dict[str, Sampler] = {
    "ddim": sample_ddim,
    "euler": sample_euler,
    "heun": sample_heun,
    "dpmpp_2m": sample_dpmpp_2m,
}
INDEXED_SAMPLERS: dict[str, Callable[..., torch.Tensor]] = {
    "ddim": ddim_indexed,
    "euler": euler_indexed,
    "heun": heun_indexed,
    "dpmpp_2m": dpmpp_2m_indexed,
}


def _check_sampler(name: str, sigmas: torch.Tensor) -> None:
    """Raise for an unknown sampler name or a malformed schedule."""
    if name not in SAMPLERS:
        raise ValueError(f"unknown sampler {name!r}; valid: {', '.join(SAMPLERS)}")
    if sigmas.ndim != 1 or len(sigmas) < 2:
        raise ValueError(f"sigmas must be 1-D with at least 2 entries, got shape {tuple(sigmas.shape)}")


def sample(name: str, denoiser: Denoiser, x: torch.Tensor, sigmas: torch.Tensor) -> torch.Tensor:
    """Run the named sampler (a key of SAMPLERS) from x at sigmas[0]; returns x at sigmas[-1]."""
    _check_sampler(name, sigmas)
    return SAMPLERS[name](denoiser, x, sigmas)


def sample_indexed(
    name: str, den: IndexedDenoiser, x: torch.Tensor, sigmas: torch.Tensor, host: list[float] | None = None
) -> torch.Tensor:
    """`sample` with a denoiser told the schedule index i instead of sigma (B,): it may then
    use work precomputed per noise level (the fast sampling path). Same steps, same arithmetic.
    `host`: the sigmas as Python floats, if already known (else read once here)."""
    _check_sampler(name, sigmas)
    return INDEXED_SAMPLERS[name](den, x, sigmas, host)


def denoiser_calls(name: str, sigmas: torch.Tensor) -> int:
    """Network evaluations the named sampler makes on `sigmas` (Heun: 2 per step, 1 to zero)."""
    if name not in SAMPLERS:
        raise ValueError(f"unknown sampler {name!r}; valid: {', '.join(SAMPLERS)}")
    n = len(sigmas) - 1
    if name == "heun":
        return 2 * n - int((sigmas[1:] == 0).sum())
    return n


__all__ = [
    "Denoiser", "IndexedDenoiser", "Sampler", "SAMPLERS", "INDEXED_SAMPLERS", "SCHEDULES", "sample_indexed", "exponential_sigmas", "karras_sigmas",
    "make_sigmas", "sample", "sample_ddim", "sample_euler", "sample_heun", "sample_dpmpp_2m",
    "denoiser_calls",
]
