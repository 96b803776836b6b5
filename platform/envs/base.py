"""The EnvAdapter contract: every simulator the protocols drive looks like this."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import numpy as np


class EnvAdapter(ABC):
    """A simulator with CALVIN-style observations and 7-d relative actions.

    Observations are dicts with `rgb_static` (H, W, 3) uint8, `rgb_gripper` (h, w, 3) uint8,
    `robot_obs` (15,) and `scene_obs` (24,) float32.
    """

    @abstractmethod
    def reset(self, seed: int | None = None, state: dict[str, Any] | None = None) -> dict:
        """Reset to a seeded random scene or to an explicit state; return the observation."""

    @abstractmethod
    def step(self, action: np.ndarray) -> tuple[dict, dict]:
        """Apply one 7-d relative action (gripper -1 close / +1 open); return obs, info."""

    @abstractmethod
    def get_info(self) -> dict:
        """Everything a task oracle needs to judge success between two moments."""

    def close(self) -> None:  # noqa: B027 - optional hook, a no-op by default
        """Release simulator resources."""
