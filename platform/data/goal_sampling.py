"""Goal-frame sampling for goal-conditioned play windows (paper, Method: goal sampling).

Paper: "the offset j is sampled from the geometric distribution with bounds j in [20, 50] and
probability 0.1", counted from the observation frame t. The goal frame is t + j, clipped to the
last frame of the contiguous recording segment that contains t.

Note: the authors' loader (`ExtendedDiskDataset`, docs/reference_impl.md, "Goal window sampling") does
something slightly different: `window = 1 + geometric(0.1)` rejection-sampled into [21, 50], and
`goal = (t + action_chunk) + window`, i.e. the goal is 31-60 frames after the observation for a
10-step chunk. `goal_offset_mode="authors"` reproduces that; "paper" (the default) follows the
text. Both clip to the segment end.
"""

from __future__ import annotations

import numpy as np

from platform.config.calvin import GOAL_OFFSET_MODES


def sample_goal_offset(
    rng: np.random.Generator, p: float = 0.1, low: int = 20, high: int = 50
) -> int:
    """One geometric(p) draw (support 1, 2, ...) rejection-sampled into [low, high]."""
    _check(p, low, high)
    while True:
        k = int(rng.geometric(p))
        if low <= k <= high:
            return k


def sample_goal_offsets(
    rng: np.random.Generator, n: int, p: float = 0.1, low: int = 20, high: int = 50
) -> np.ndarray:
    """`n` independent draws of `sample_goal_offset`, vectorised: (n,) int64."""
    _check(p, low, high)
    out = np.empty(0, dtype=np.int64)
    # acceptance probability of one draw, to size each round of proposals
    accept = max((1 - p) ** (low - 1) - (1 - p) ** high, 1e-6)
    while out.size < n:
        need = n - out.size
        k = rng.geometric(p, size=int(need / accept * 1.2) + 8)
        out = np.concatenate([out, k[(k >= low) & (k <= high)][:need].astype(np.int64)])
    return out


def goal_offsets(
    rng: np.random.Generator,
    n: int,
    *,
    mode: str = "paper",
    p: float = 0.1,
    low: int = 20,
    high: int = 50,
    action_chunk: int = 10,
) -> np.ndarray:
    """Offsets of the goal frame from the observation frame t, (n,) int64, for `mode`.

    "paper":   j ~ geometric(p) in [low, high].
    "authors": action_chunk + w, w = 1 + geometric(p) in [low + 1, high] (31-60 for the defaults).
    """
    if mode == "paper":
        return sample_goal_offsets(rng, n, p, low, high)
    if mode == "authors":
        return action_chunk + 1 + sample_goal_offsets(rng, n, p, low, high - 1)
    raise ValueError(f"goal_offset_mode must be one of {GOAL_OFFSET_MODES}, got {mode!r}")


def goal_offset_range(mode: str, low: int, high: int, action_chunk: int) -> tuple[int, int]:
    """Inclusive (min, max) offset from t before segment clipping, for `mode`."""
    if mode == "paper":
        return low, high
    if mode == "authors":
        return action_chunk + low + 1, action_chunk + high
    raise ValueError(f"goal_offset_mode must be one of {GOAL_OFFSET_MODES}, got {mode!r}")


def goal_frames(t: np.ndarray, offsets: np.ndarray, segment_end: np.ndarray) -> np.ndarray:
    """Goal frame ids: t + offset, clipped to the inclusive end of t's contiguous segment."""
    return np.minimum(np.asarray(t) + np.asarray(offsets), np.asarray(segment_end))


def truncated_geometric_mean(p: float, low: int, high: int) -> float:
    """Exact mean of geometric(p) conditioned on [low, high] (for tests and docs)."""
    k = np.arange(low, high + 1, dtype=np.float64)
    w = (1 - p) ** (k - 1) * p
    return float((k * w).sum() / w.sum())


def _check(p: float, low: int, high: int) -> None:
    if not 0.0 < p <= 1.0:
        raise ValueError(f"goal_p must be in (0, 1], got {p}")
    if not 1 <= low <= high:
        raise ValueError(f"goal bounds must satisfy 1 <= low <= high, got low={low}, high={high}")
