"""The statistics of every results table (platform/stats.py), checked on synthetic chain
outcomes against values computed independently (scipy, and the textbook formulas)."""

from __future__ import annotations

import numpy as np
import pytest

from platform import stats

scipy_stats = pytest.importorskip("scipy.stats")


def _bernoulli(p: float, n: int, seed: int) -> np.ndarray:
    """Exactly round(p * n) successes in a seeded random order."""
    out = np.zeros(n)
    out[: round(p * n)] = 1.0
    return np.random.default_rng(seed).permutation(out)


def test_a_rate_from_one_seed_gets_wilsons_interval():
    e = stats.estimate([_bernoulli(0.3, 100, 0)])
    ci = scipy_stats.binomtest(30, 100).proportion_ci(confidence_level=0.95, method="wilson")
    assert e.method == "wilson" and e.mean == pytest.approx(0.3)
    assert (e.lo, e.hi) == pytest.approx((ci.low, ci.high), abs=1e-12)
    assert e.units == 100 and e.seeds == 1


def test_settings_at_0_3_and_0_7_differ_and_equal_ones_do_not():
    low, high = [_bernoulli(0.3, 100, 1)], [_bernoulli(0.7, 100, 2)]
    out = stats.compare_all({"ref": low, "high": high, "same": [low[0].copy()]}, "ref")
    c = out["high"]
    assert c.diff == pytest.approx(0.4) and c.lo > 0 and c.verdict == "better" and c.p_holm < 0.001
    # the bootstrap interval of a paired difference of means: close to the normal one
    d = high[0] - low[0]
    half = 1.96 * d.std(ddof=1) / np.sqrt(d.size)
    assert c.lo == pytest.approx(0.4 - half, abs=0.03) and c.hi == pytest.approx(0.4 + half, abs=0.03)
    same = out["same"]
    assert same.diff == 0 and same.p == 1.0 and same.verdict == "no detectable difference"
    worse = stats.compare_all({"ref": high, "low": low}, "ref")["low"]
    assert worse.verdict == "worse"
    assert stats.compare_all({"ref": high, "low": low}, "ref", mode="min")["low"].verdict == "better"


def test_paired_permutation_p_matches_scipys():
    a, b = _bernoulli(0.55, 100, 3), _bernoulli(0.45, 100, 4)
    p, paired = stats.permutation_p([a], [b], n_perm=20_000)
    ref = scipy_stats.permutation_test((a - b,), lambda d: np.mean(d), permutation_type="samples",
                                       n_resamples=20_000, alternative="two-sided", random_state=0)
    assert paired and 0.05 < ref.pvalue < 0.9
    assert p == pytest.approx(ref.pvalue, abs=0.02)


def test_unpaired_permutation_p_matches_scipys():
    a, b = _bernoulli(0.55, 80, 5), _bernoulli(0.4, 100, 6)  # unequal sizes: not paired
    p, paired = stats.permutation_p([a], [b], n_perm=20_000)
    ref = scipy_stats.permutation_test((a, b), lambda x, y: np.mean(x) - np.mean(y),
                                       permutation_type="independent", n_resamples=20_000,
                                       alternative="two-sided", random_state=0)
    assert not paired and p == pytest.approx(ref.pvalue, abs=0.02)


def test_holm_adjusts_in_step_down_order():
    raw = [0.01, 0.04, 0.03, 0.2]
    m = len(raw)
    order = np.argsort(raw)
    expected = [0.0] * m
    running = 0.0
    for rank, i in enumerate(order):  # textbook: max over the smaller p's of (m - rank) p, capped at 1
        running = max(running, min(1.0, (m - rank) * raw[i]))
        expected[i] = running
    assert stats.holm(raw) == pytest.approx(expected)
    assert stats.holm(raw) == pytest.approx([0.04, 0.09, 0.09, 0.2])


def test_holm_turns_a_nominally_significant_row_into_no_detectable_difference():
    ref = _bernoulli(0.5, 100, 7)
    better = ref.copy()
    better[np.nonzero(ref == 0)[0][:6]] = 1.0  # six chains more succeed: exact p = 2 / 2**6
    alone = stats.compare_all({"ref": [ref], "b": [better]}, "ref")["b"]
    assert alone.p == pytest.approx(2 / 64, abs=0.006) and alone.verdict == "better"
    # three such comparisons in one table: Holm multiplies the smallest p by 3
    table = stats.compare_all({"ref": [ref], "b1": [better], "b2": [better.copy()], "b3": [better.copy()]}, "ref")
    ps = [table[k].p for k in ("b1", "b2", "b3")]
    assert [table[k].p_holm for k in ("b1", "b2", "b3")] == pytest.approx(stats.holm(ps))
    assert min(t.p_holm for t in table.values()) == pytest.approx(3 * min(ps))
    assert all(t.p_holm > 0.05 and t.verdict == "no detectable difference" for t in table.values())


def test_seed_to_seed_variation_widens_the_interval():
    seeds = [_bernoulli(p, 100, 9 + i) for i, p in enumerate((0.2, 0.5, 0.8))]
    e = stats.estimate(seeds)
    pooled = scipy_stats.binomtest(150, 300).proportion_ci(method="wilson")
    assert e.method == "bootstrap(seeds, units)+wilson" and e.seeds == 3 and e.units == 300
    assert (e.hi - e.lo) > 3 * (pooled.high - pooled.low)
    assert e.lo < 0.35 and e.hi > 0.65


def test_a_count_metric_from_one_seed_is_bootstrapped_not_wilson():
    lengths = np.random.default_rng(0).integers(0, 6, 100).astype(float)
    e = stats.estimate([lengths], rate=False)
    se = lengths.std(ddof=1) / np.sqrt(lengths.size)
    assert e.method == "bootstrap(units)"
    assert e.lo == pytest.approx(lengths.mean() - 1.96 * se, abs=0.05)
    assert e.hi == pytest.approx(lengths.mean() + 1.96 * se, abs=0.05)


def test_detectable_difference_is_the_power_formula():
    z = scipy_stats.norm.ppf
    assert stats.detectable_difference(0.1) == pytest.approx((z(0.975) + z(0.8)) * 0.1)
    assert stats.detectable_difference(0.1, m=3) == pytest.approx((z(1 - 0.05 / 6) + z(0.8)) * 0.1)
    assert np.isnan(stats.detectable_difference(0.0))  # no variation: cannot be sized


def test_identical_outcomes_never_read_as_certainty():
    zeros = [np.zeros(10), np.zeros(10)]
    rate = stats.estimate(zeros)  # two seeds, 20 failed chains: Wilson's bound, not [0, 0]
    assert rate.lo == 0 and rate.hi == pytest.approx(stats.wilson(0, 20)[1]) and rate.hi > 0.1
    count = stats.estimate(zeros, rate=False)
    assert count.method == "no variation" and stats.fmt_estimate(count) == "0.000 (no variation in 20)"


def test_a_single_seed_never_reads_as_certainty():
    e = stats.estimate([_bernoulli(0.25, 20, 11)])
    assert e.hi - e.lo > 0.3  # 20 chains: the interval is wide, not "± 0.000"
    assert stats.fmt_estimate(e).startswith("0.250 [0.")


@pytest.mark.parametrize("seeds", [1, 2])
def test_a_one_seed_table_says_its_verdicts_compare_trained_policies_not_settings(seeds):
    from platform.sweep.results import build_table, format_table

    rows = [{"params": {"m": m}, "seed": s, "units": {"eval/avg_len": list(_bernoulli(p, 40, 10 * s + i) * 5)}}
            for i, (m, p) in enumerate(((0.5, 0.2), (0.75, 0.8))) for s in range(seeds)]
    table = build_table(rows, ["m"], ["eval/avg_len"], "eval/avg_len", "max", {"m": 0.75}, counts=("eval/avg_len",))
    text = format_table(table, ["eval/avg_len"])
    assert f"| {40 * seeds} ({seeds} x 40) |" in text and "worse" in text
    assert ("With one training seed per setting" in text) == (seeds == 1)
