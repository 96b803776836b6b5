"""The EDM diffusion section of a policy config (MDT, MDT-V and Distill-D share it).

Distill-D uses this same dataclass as MDT: same continuous-time EDM, noise density, sigma range,
schedule and sampler (paper: "to guarantee a fair comparison").
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from models.config import check, check_at_least, check_positive
from models.diffusion.sampling import SAMPLERS, SCHEDULES


@dataclass
class DiffusionConfig:
    """EDM diffusion settings (paper Sec. score-based policy and App. Tab. hyperparameters)."""

    sigma_data: float = 0.5
    sigma_min: float = 0.001  # training truncation and default sampling sigma_min
    sigma_max: float = 80.0
    # sampling sigma_min: paper 0.001 (default); the authors' standalone eval uses 1.0
    sampling_sigma_min: float = 0.001
    sampling_steps: int = 10  # paper Tab. hyperparameters "Sampling Steps 10"
    # where sampling starts; None: sigma_max (paper and authors: 80)
    sampling_sigma_max: float | None = None
    # paper Tab. hyperparameters "Sampler DDIM" (default); also euler (= DDIM in exact
    # arithmetic for EDM's sigma(t) = t, Karras et al. 2022 Sec. 3), heun, dpmpp_2m
    sampler: str = "ddim"
    # paper Tab. hyperparameters "Time steps Exponential" (default); or karras (EDM Eq. 5)
    schedule: str = "exponential"
    karras_rho: float = 7.0  # rho of the karras schedule (EDM's 7)
    # log-logistic density of ln(sigma): loc = ln(sigma_data) (authors), scale 0.5
    density_scale: float = 0.5

    # fields that only change sampling: a checkpoint may be evaluated with other values
    EVAL_TIME_FIELDS: ClassVar[tuple[str, ...]] = (
        "sampling_sigma_min", "sampling_steps", "sampling_sigma_max", "sampler", "schedule",
        "karras_rho",
    )

    def __post_init__(self) -> None:
        check_positive(self, "diffusion", ("sigma_data", "sigma_min"))
        check(self.sigma_max > self.sigma_min, "diffusion.sigma_max", self.sigma_max,
              f"must be > sigma_min={self.sigma_min}")
        check(self.sampling_sigma_max is None or self.sampling_sigma_max > 0,
              "diffusion.sampling_sigma_max", self.sampling_sigma_max, "must be > 0 or null")
        top = self.start_sigma
        check(0 < self.sampling_sigma_min <= top, "diffusion.sampling_sigma_min",
              self.sampling_sigma_min, f"must be in (0, sampling sigma_max={top}]")
        check_at_least(self, "diffusion", ("sampling_steps",), 1)
        check(self.sampler in SAMPLERS, "diffusion.sampler", self.sampler,
              f"must be one of {', '.join(SAMPLERS)}")
        check(self.schedule in SCHEDULES, "diffusion.schedule", self.schedule,
              f"must be one of {', '.join(SCHEDULES)}")
        check_positive(self, "diffusion", ("karras_rho", "density_scale"))

    @property
    def start_sigma(self) -> float:
        """The sigma sampling starts from: sampling_sigma_max, else sigma_max."""
        return self.sigma_max if self.sampling_sigma_max is None else self.sampling_sigma_max


__all__ = ["DiffusionConfig"]
