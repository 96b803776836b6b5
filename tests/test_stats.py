"""The statistics of every results table (platform/stats.py), checked on synthetic chain
outcomes against values computed independently (scipy, and the textbook formulas)."""

from __future__ import annotations

import numpy as np
import pytest

from platform import stats, tdist

scipy_stats = pytest.importorskip("scipy.stats")


def _bernoulli(p: float, n: int, seed: int) -> np.ndarray:
    """Exactly round(p * n) successes in a seeded random order."""
    out = np.zeros(n)
    out[: round(p * n)] = 1.0
    return np.random.default_rng(seed).permutation(out)


def test_a_rate_from_one_seed_gets_wilsons_interval():
    e = stats.estimate([_bernoulli(0.3, 100, 0)])
    ci = scipy_stats.binomtest(30, 100).proportion_ci(confidence_level=0.95, method="wilson")
    assert e.method == "1 seed: wilson(chains)" and e.mean == pytest.approx(0.3)
    assert (e.lo, e.hi) == pytest.approx((ci.low, ci.high), abs=1e-12)
    assert e.units == 100 and e.seeds == 1


def _seeds(means: list[float], n: int = 50, seed: int = 0, sd: float = 1.3) -> list[np.ndarray]:
    """Per seed, n chain values around that seed's mean."""
    rng = np.random.default_rng(seed)
    return [m + sd * rng.standard_normal(n) for m in means]


def test_the_t_distribution_matches_printed_tables_and_scipy():
    # printed two-sided 95 % critical values of Student's t
    for df, crit in ((1, 12.706), (2, 4.303), (3, 3.182), (4, 2.776), (10, 2.228), (30, 2.042)):
        assert tdist.t_ppf(0.975, df) == pytest.approx(crit, abs=5e-4)
        assert tdist.t_cdf(crit, df) == pytest.approx(0.975, abs=1e-4)
    for df in (1.0, 1.7, 2.0, 3.3, 7.5, 60.0):
        for q in (0.6, 0.9, 0.995, 0.9999):
            assert tdist.t_ppf(q, df) == pytest.approx(scipy_stats.t.ppf(q, df), rel=1e-8)
        for x in (-4.0, 0.3, 2.5, 25.0):
            assert tdist.t_cdf(x, df) == pytest.approx(scipy_stats.t.cdf(x, df), abs=1e-12)
            assert tdist.t_sf2(x, df) == pytest.approx(2 * scipy_stats.t.sf(abs(x), df), rel=1e-9)


def test_a_settings_estimate_is_the_t_interval_of_its_seed_means():
    seeds = _seeds([1.0, 1.5, 1.2], seed=1)
    means = [g.mean() for g in seeds]
    e = stats.estimate(seeds, rate=False)
    lo, hi = scipy_stats.t.interval(0.95, 2, loc=np.mean(means), scale=scipy_stats.sem(means))
    assert e.method == "t(seed means, 2 df)" and e.df == 2 and e.seeds == 3 and e.chains == 50
    assert (e.lo, e.hi) == pytest.approx((lo, hi), rel=1e-9)


def test_a_comparison_is_the_two_sample_t_test_on_seed_means():
    a, b = _seeds([2.0, 2.4, 1.9], seed=2), _seeds([1.1, 1.5, 1.3], seed=3)
    ma, mb = [g.mean() for g in a], [g.mean() for g in b]
    c = stats.compare(a, b)
    ref = scipy_stats.ttest_ind(ma, mb, equal_var=True)  # balanced: the mixed model's exact test
    assert c.method == "welch(seed means)" and c.seed_level and c.df == 4
    assert c.diff == pytest.approx(np.mean(ma) - np.mean(mb)) and c.p == pytest.approx(ref.pvalue, rel=1e-8)
    ci = ref.confidence_interval(0.95)
    assert (c.lo, c.hi) == pytest.approx((ci.low, ci.high), rel=1e-8)
    # unbalanced seeds: Welch-Satterthwaite
    b4 = b + _seeds([1.2], seed=4)
    welch = scipy_stats.ttest_ind(ma, [g.mean() for g in b4], equal_var=False)
    c4 = stats.compare(a, b4)
    assert c4.p == pytest.approx(welch.pvalue, rel=1e-8) and c4.df == pytest.approx(welch.df, rel=1e-9)


def test_verdicts_read_better_worse_and_no_difference_by_mode():
    low, high = _seeds([1.0, 1.1, 0.9], seed=5, sd=0.3), _seeds([2.0, 2.1, 1.9], seed=6, sd=0.3)
    out = stats.compare_all({"ref": low, "high": high, "same": [g.copy() for g in low]}, "ref")
    assert out["high"].verdict == "better" and out["high"].lo > 0 and out["high"].p_holm < 0.01
    assert out["same"].diff == 0 and out["same"].verdict == stats.NO_DIFFERENCE
    assert stats.compare_all({"ref": high, "low": low}, "ref")["low"].verdict == "worse"
    assert stats.compare_all({"ref": high, "low": low}, "ref", mode="min")["low"].verdict == "better"


def test_one_seed_never_gives_better_or_worse_however_large_the_chain_difference():
    low, high = [_bernoulli(0.1, 200, 1)], [_bernoulli(0.9, 200, 2)]
    c = stats.compare_all({"ref": low, "high": high}, "ref")["high"]
    assert c.p < 1e-10 and c.lo > 0.7  # the two trained policies surely differ on these chains
    assert c.verdict == stats.ONE_SEED and not c.seed_level and np.isnan(c.p_holm)
    mixed = stats.compare_all({"ref": _seeds([1.0, 1.2]), "one": _seeds([3.0], seed=1)}, "ref")["one"]
    assert mixed.verdict == stats.ONE_SEED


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
    ref = _seeds([1.0, 1.3, 1.1, 1.2], seed=7, sd=0.2)
    better = _seeds([1.3, 1.6, 1.4, 1.5], seed=8, sd=0.2)
    alone = stats.compare_all({"ref": ref, "b": better}, "ref")["b"]
    assert 0.05 / 3 < alone.p < 0.05 and alone.verdict == "better"
    copies = {f"b{i}": [g.copy() for g in better] for i in range(1, 4)}
    table = stats.compare_all({"ref": ref, **copies}, "ref")  # three such rows: Holm triples p
    ps = [table[k].p for k in copies]
    assert [table[k].p_holm for k in copies] == pytest.approx(stats.holm(ps))
    assert all(t.p_holm > 0.05 and t.verdict == stats.NO_DIFFERENCE for t in table.values())


def test_seed_to_seed_variation_widens_the_interval():
    seeds = [_bernoulli(p, 100, 9 + i) for i, p in enumerate((0.2, 0.5, 0.8))]
    e = stats.estimate(seeds)
    pooled = scipy_stats.binomtest(150, 300).proportion_ci(method="wilson")
    assert e.method == "t(seed means, 2 df)" and e.seeds == 3 and e.units == 300
    assert (e.hi - e.lo) > 3 * (pooled.high - pooled.low)
    assert e.lo < 0.35 and e.hi > 0.65


def test_a_count_metric_from_one_seed_gets_the_chains_t_interval_not_wilson():
    lengths = np.random.default_rng(0).integers(0, 6, 100).astype(float)
    e = stats.estimate([lengths], rate=False)
    lo, hi = scipy_stats.t.interval(0.95, 99, loc=lengths.mean(), scale=scipy_stats.sem(lengths))
    assert e.method == "1 seed: t(chains)"
    assert (e.lo, e.hi) == pytest.approx((lo, hi), rel=1e-9)


def test_detectable_difference_is_the_power_formula():
    z = scipy_stats.norm.ppf
    assert stats.detectable_difference(0.1) == pytest.approx((z(0.975) + z(0.8)) * 0.1)
    assert stats.detectable_difference(0.1, m=3) == pytest.approx((z(1 - 0.05 / 6) + z(0.8)) * 0.1)
    t = scipy_stats.t.ppf
    assert stats.detectable_difference(0.1, df=4) == pytest.approx((t(0.975, 4) + t(0.8, 4)) * 0.1)
    assert np.isnan(stats.detectable_difference(0.0))  # no variation: cannot be sized


def test_seeds_needed_is_the_fewest_that_reach_the_power():
    k = stats.seeds_needed(1.0, tau=0.35, sigma=1.3, chains=50)
    var = 0.35 ** 2 + 1.3 ** 2 / 50
    assert stats.detectable_difference(np.sqrt(2 * var / k), df=2 * k - 2) <= 1.0
    assert stats.detectable_difference(np.sqrt(2 * var / (k - 1)), df=2 * k - 4) > 1.0
    assert stats.seeds_needed(0.5, 0.35, 1.3, 50) > k  # a smaller difference needs more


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


@pytest.mark.parametrize("seeds", [1, 3])
def test_a_one_seed_table_says_its_rows_compare_trained_policies_not_settings(seeds):
    from platform.sweep.results import build_table, format_table

    rows = [{"params": {"m": m}, "seed": s, "units": {"eval/avg_len": list(_bernoulli(p, 40, 10 * s + i) * 5)}}
            for i, (m, p) in enumerate(((0.5, 0.2), (0.75, 0.8))) for s in range(seeds)]
    table = build_table(rows, ["m"], ["eval/avg_len"], "eval/avg_len", "max", {"m": 0.75}, counts=("eval/avg_len",))
    text = format_table(table, ["eval/avg_len"])
    assert f"| {40 * seeds} ({seeds} x 40) |" in text
    assert ("worse" in text) == (seeds == 3) and (stats.ONE_SEED in text) == (seeds == 1)
    assert ("A row with one training seed compares" in text) == (seeds == 1)
    source = "on record: " + stats.SPREADS["eval/avg_len"].source if seeds == 1 else "measured in this table"
    assert f"({source}): " in text and "Seeds per setting a verdict on avg_len needs at 40 chains each" in text
    assert "for a true Δ of 0.3, " in text and "for the largest difference here" in text
