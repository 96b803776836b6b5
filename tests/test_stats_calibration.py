"""The verdict rule's calibration on synthetic chain outcomes with the play table's measured
spreads (platform.stats.SPREADS; the model is benchmarks/verdict_power.py's): identical
settings read "better"/"worse" at most alpha of the time, fixed or sequential, and the
between-seed spread is in the p-value and the interval."""

from __future__ import annotations

import math

import numpy as np
import pytest

from benchmarks.verdict_power import rejects, sequential_run, simulate
from platform import stats

SPREAD = stats.SPREADS["eval/avg_len"]


def _bound(reps: int) -> float:
    """alpha plus 3 Monte-Carlo standard errors of a rate that is exactly alpha."""
    return stats.ALPHA + 3 * math.sqrt(stats.ALPHA * (1 - stats.ALPHA) / reps)


@pytest.mark.parametrize("seeds", [2, 3, 5])
def test_identical_settings_read_better_or_worse_at_most_alpha_of_the_time(seeds):
    # 6,000 pairs: the rate within +-0.006 (2 Monte-Carlo SE); at 2,000 one stream of the
    # measured spreads read 0.067 at 3 seeds where 8,000 pairs of another read 0.047
    reps, rng = 6000, np.random.default_rng(25 + seeds)
    a, b = simulate(rng, reps, seeds, 50, SPREAD), simulate(rng, reps, seeds, 50, SPREAD)
    verdicts = [stats.compare_all({"a": list(a[r]), "b": list(b[r])}, "b")["a"].verdict for r in range(reps)]
    rate = np.mean([rejects(v) for v in verdicts])
    assert rate <= _bound(reps)
    assert rate >= 0.015  # calibrated, not a rule that never speaks


def test_sequential_evaluation_keeps_the_aa_rate_over_all_its_looks():
    reps, rng = 600, np.random.default_rng(7)
    a, b = simulate(rng, reps, 3, 50, SPREAD), simulate(rng, reps, 3, 50, SPREAD)
    runs = [sequential_run(a[r], b[r], 10, 50) for r in range(reps)]
    assert np.mean([rejects(v) for v, _ in runs]) <= _bound(reps)
    assert np.mean([used for _, used in runs]) < 0.7 * 50  # and identical settings stop early


def test_with_three_seeds_p_and_interval_change_when_only_the_between_seed_spread_changes():
    rng = np.random.default_rng(3)
    chains = 1.3 * rng.standard_normal((2, 3, 50))  # the same chain-level noise in both cases
    chains -= chains.mean(axis=2, keepdims=True)
    offsets = np.array([[1, -3, 2], [-4, 5, -1]]) / 3  # seed effects, mean 0 in each setting

    def arms(tau: float) -> dict[str, list[np.ndarray]]:
        return {"a": [1.9 + tau * offsets[0, s] + chains[0, s] for s in range(3)],
                "b": [1.4 + tau * offsets[1, s] + chains[1, s] for s in range(3)]}

    small, large = (stats.compare_all(arms(tau), "b")["a"] for tau in (0.1, 0.6))
    assert small.diff == pytest.approx(0.5) and large.diff == pytest.approx(0.5)
    assert large.p > 5 * small.p and (large.hi - large.lo) > 3 * (small.hi - small.lo)
    assert (small.verdict, large.verdict) == ("better", stats.NO_DIFFERENCE)


def test_the_rule_finds_a_large_difference_and_power_grows_with_seeds():
    """Power at the measured spreads (benchmarks/verdict_power.py prints the whole table):
    a true avg_len difference of 1.0 is found most of the time with 5 seeds, less with 3, and
    one of 0.5 less often than one of 1.0; a rule that never speaks, or ignores seeds, fails."""
    from benchmarks.verdict_power import fixed_rates

    rates = {(k, d): fixed_rates(np.random.default_rng(11), 1000, k, 50, SPREAD, d)
             for k, d in ((5, 1.0), (3, 1.0), (5, 0.5))}
    assert rates[(5, 1.0)] >= 0.65  # 0.76 measured (1,000 pairs; 2 Monte-Carlo SE 0.03)
    assert rates[(3, 1.0)] < rates[(5, 1.0)] - 0.15 and rates[(5, 0.5)] < rates[(5, 1.0)] - 0.25
