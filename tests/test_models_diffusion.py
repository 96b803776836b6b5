"""Specification tests for models/diffusion: EDM preconditioning, noise density, DDIM."""

from __future__ import annotations

import math

import pytest
import torch

from models.diffusion.edm import edm_c_noise, edm_denoise, edm_loss, edm_loss_weight, edm_scalings
from models.diffusion.noise import log_logistic_cdf, log_logistic_pdf, sample_log_logistic
from models.diffusion.sampling import exponential_sigmas, sample_ddim

SD = 0.5
LOC, SCALE, SMIN, SMAX = math.log(0.5), 0.5, 0.001, 80.0


pytestmark = pytest.mark.usefixtures("torch_one_thread")


@pytest.mark.parametrize("sigma", [0.001, 0.5, 1.0, 80.0])
def test_edm_coefficients_match_hand_computed_values(sigma: float) -> None:
    c_skip, c_out, c_in = edm_scalings(torch.tensor([sigma], dtype=torch.float64), SD)
    assert c_skip.item() == pytest.approx(SD**2 / (sigma**2 + SD**2), rel=1e-12)
    assert c_out.item() == pytest.approx(sigma * SD / math.sqrt(sigma**2 + SD**2), rel=1e-12)
    assert c_in.item() == pytest.approx(1 / math.sqrt(sigma**2 + SD**2), rel=1e-12)


def test_edm_coefficients_at_sigma_data_are_half_and_sqrt_half() -> None:
    c_skip, c_out, c_in = edm_scalings(torch.tensor(0.5, dtype=torch.float64), SD)
    assert c_skip.item() == pytest.approx(0.5)
    assert c_out.item() == pytest.approx(0.25 / math.sqrt(0.5))
    assert c_in.item() == pytest.approx(math.sqrt(2.0))


def test_c_noise_is_quarter_log_sigma() -> None:
    s = torch.tensor([0.001, 0.5, 1.0, 80.0], dtype=torch.float64)
    assert torch.allclose(edm_c_noise(s), torch.log(s) / 4)
    assert edm_c_noise(torch.tensor(1.0)).item() == 0.0


def test_denoiser_is_skip_plus_scaled_network_output_on_scaled_input() -> None:
    x = torch.randn(3, 10, 7, dtype=torch.float64)
    sigma = torch.tensor([0.01, 0.5, 20.0], dtype=torch.float64)
    seen = {}

    def net(x_in: torch.Tensor, c_noise: torch.Tensor) -> torch.Tensor:
        seen["x_in"], seen["c_noise"] = x_in, c_noise
        return torch.ones_like(x_in)

    out = edm_denoise(net, x, sigma, SD)
    c_skip, c_out, c_in = (c.view(-1, 1, 1) for c in edm_scalings(sigma, SD))
    assert torch.allclose(seen["x_in"], c_in * x)
    assert torch.allclose(seen["c_noise"], torch.log(sigma) / 4)
    assert torch.allclose(out, c_skip * x + c_out)


def test_f_target_loss_equals_lambda_weighted_denoiser_loss() -> None:
    """k-diffusion's F-target loss == paper Eq. (SM loss) with lambda(sigma) = 1 / c_out^2."""
    torch.manual_seed(0)
    x0 = torch.rand(4, 10, 7, dtype=torch.float64) * 2 - 1
    noise = torch.randn_like(x0)
    sigma = torch.tensor([0.002, 0.3, 2.0, 70.0], dtype=torch.float64)
    w = torch.randn(7, 7, dtype=torch.float64)

    def net(x_in: torch.Tensor, c_noise: torch.Tensor) -> torch.Tensor:
        return torch.tanh(x_in @ w) * (1 + c_noise.view(-1, 1, 1))

    f_loss = edm_loss(net, x0, sigma, noise, SD, reduction="none")
    denoised = edm_denoise(net, x0 + sigma.view(-1, 1, 1) * noise, sigma, SD)
    d_loss = edm_loss_weight(sigma, SD) * ((denoised - x0) ** 2).flatten(1).mean(1)
    assert torch.allclose(f_loss, d_loss, rtol=1e-9)
    assert edm_loss(net, x0, sigma, noise, SD).item() == pytest.approx(f_loss.mean().item())


def test_training_noise_samples_stay_within_sigma_bounds() -> None:
    s = sample_log_logistic(200_000, LOC, SCALE, SMIN, SMAX, dtype=torch.float64)
    assert s.min().item() >= SMIN and s.max().item() <= SMAX
    assert torch.isfinite(s).all()


def test_training_noise_histogram_matches_truncated_log_logistic_density() -> None:
    g = torch.Generator().manual_seed(0)
    n = 200_000
    s = sample_log_logistic(n, LOC, SCALE, SMIN, SMAX, dtype=torch.float64, generator=g)
    edges = torch.logspace(math.log10(SMIN), math.log10(SMAX), 25, dtype=torch.float64)
    counts = torch.histogram(s, bins=edges).hist
    expected = n * torch.diff(log_logistic_cdf(edges, LOC, SCALE, SMIN, SMAX))
    keep = expected > 50
    # chi-square-ish bound: every well-populated bin within 5 standard deviations
    assert ((counts[keep] - expected[keep]).abs() <= 5 * expected[keep].sqrt() + 5).all()
    # median of ln(sigma) is loc (the truncation is nearly symmetric in log space)
    assert torch.log(s).median().item() == pytest.approx(LOC, abs=0.02)


def test_truncated_density_integrates_to_one_and_is_the_cdf_derivative() -> None:
    ls = torch.linspace(math.log(SMIN), math.log(SMAX), 200_001, dtype=torch.float64)
    s = ls.exp()
    pdf = log_logistic_pdf(s, LOC, SCALE, SMIN, SMAX)
    assert torch.trapezoid(pdf * s, ls).item() == pytest.approx(1.0, abs=1e-6)
    cdf = log_logistic_cdf(s, LOC, SCALE, SMIN, SMAX)
    assert cdf[0].item() == pytest.approx(0.0, abs=1e-12) and cdf[-1].item() == pytest.approx(1.0)
    mid = torch.tensor([0.05, 0.5, 3.0], dtype=torch.float64)
    h = 1e-6
    num = (log_logistic_cdf(mid + h, LOC, SCALE, SMIN, SMAX) - log_logistic_cdf(mid - h, LOC, SCALE, SMIN, SMAX)) / (2 * h)
    assert torch.allclose(num, log_logistic_pdf(mid, LOC, SCALE, SMIN, SMAX), rtol=1e-5)
    assert log_logistic_pdf(torch.tensor([1e-4, 100.0], dtype=torch.float64), LOC, SCALE, SMIN, SMAX).sum() == 0


def test_exponential_schedule_runs_log_linearly_from_sigma_max_to_sigma_min_then_zero() -> None:
    s = exponential_sigmas(10, 0.001, 80.0)
    assert s.shape == (11,)
    assert s[0].item() == pytest.approx(80.0, rel=1e-6)
    assert s[-2].item() == pytest.approx(0.001, rel=1e-5)
    assert s[-1].item() == 0.0
    ratios = s[1:-1] / s[:-2]
    assert torch.allclose(ratios, ratios[0].expand_as(ratios), rtol=1e-4)
    assert exponential_sigmas(1, 0.001, 80.0).tolist() == [80.0, 0.0]


def test_ddim_with_oracle_denoiser_returns_the_clean_data_exactly() -> None:
    torch.manual_seed(0)
    data = torch.rand(5, 10, 7) * 2 - 1
    sigmas = exponential_sigmas(10, 0.001, 80.0)
    calls = []

    def oracle(x: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
        calls.append(sigma)
        assert sigma.shape == (5,)
        return data

    out = sample_ddim(oracle, torch.randn(5, 10, 7) * 80.0, sigmas)
    assert torch.equal(out, data)
    assert len(calls) == 10  # 10 steps = 10 denoiser evaluations


def test_ddim_step_interpolates_between_sample_and_denoised_by_sigma_ratio() -> None:
    x = torch.randn(2, 3, 4)
    sigmas = torch.tensor([2.0, 0.5, 0.0])
    seen = []

    def zero(x_t: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        seen.append(x_t.clone())
        return torch.zeros_like(x_t)

    sample_ddim(zero, x, sigmas)
    assert torch.allclose(seen[1], x * 0.25)
