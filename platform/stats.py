"""The statistics of every results table: estimates with confidence intervals, comparisons
against a reference, and the one verdict rule (docs/statistics.md; equation numbers below
are that document's).

An evaluation yields one value per unit (a CALVIN chain's length, whether a LIBERO episode
succeeded) for each metric; a setting's values are grouped by training seed. The unit of
replication is the training seed: chains are measurements of one trained policy. So:
- a setting's estimate is the mean of its seed means (eq. 1) with a t interval on k - 1 df
  (eq. 2), whose variance of seed means carries both the between-seed variance tau^2 and the
  chain-level sigma^2 / n (eq. 0); with one seed there is no seed-level interval, only the
  chains' one (Wilson's for a rate), and the estimate says so in its method;
- a comparison of two settings is Welch's t on their per-seed means (eq. 3-5): for a
  balanced nested design the exact test of the linear mixed model with a seed random effect;
- `verdicts` is the one rule that turns comparisons into "better" / "worse" / "no detectable
  difference": Holm's step-down over a table's seed-level comparisons (eq. 6). A comparison
  with fewer than two seeds in an arm gets no verdict about settings (ONE_SEED);
- sequential evaluation (platform/eval/sequential.py) uses the same rule at each look, at the
  look's level (eq. 7), and stops a comparison for futility on its conditional power (eq. 8).

Only numpy and the standard library (the t distribution is computed here, eq. 9).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, replace
from statistics import NormalDist

import numpy as np

from platform.tdist import t_ppf, t_sf2

Groups = Sequence[Sequence[float]]  # per seed, the per-unit values of one metric
LEVEL = 0.95
ALPHA = 0.05
POWER = 0.8
INTERIM_ALPHA = 0.001  # a sequential look before the last one rejects only below this (eq. 7)
FUTILITY = 0.1  # conditional power below which an open comparison stops (eq. 8) ...
FUTILITY_INFO = 0.8  # ... once more chains could add at most 1/0.8 - 1 = 25 % information
ONE_SEED = "1 seed: compares these two trained policies, not the settings"
NO_DIFFERENCE = "no detectable difference"
_NORMAL = NormalDist()


@dataclass(frozen=True)
class Spread:
    """A metric's measured noise: seed means' SD tau around `mean`, chains' SD sigma."""

    mean: float
    tau: float  # SD of seed means at `chains` chains per seed, less the chain part
    sigma: float  # SD of one chain's value within a trained policy
    chains: int  # chains per seed of the runs they came from
    horizon: int  # instructions per chain (the value's maximum)
    source: str
    effects: tuple[float, ...] = (0.3, 0.5, 1.0)  # differences a table says the seeds needed for


# The play table's measured spreads of avg_len (5-instruction chains), the one place they live:
# `python -m platform.sweep sweeps/aa_seeds.yaml` (smoke preset, mask 0.75, seeds 0-3, 50 chains):
# seed means 1.12/1.36/2.08/2.10, SD 0.50 (eq. 0), chain SD sigma 1.53, tau = sqrt(0.50^2 -
# 1.53^2/50) = 0.45. The AVX2 box's A/A pairs (1.32/0.68, 1.54/2.26, 1.30/1.28) give a seed-mean
# SD of 0.39, inside four seeds' sampling error (an SD's 95 % interval from 4 seeds: x0.57-x3.7).
SPREADS: dict[str, Spread] = {
    "eval/avg_len": Spread(mean=1.67, tau=0.45, sigma=1.53, chains=50, horizon=5,
                           source="play table, smoke preset, MGF mask 0.75, seeds 0-3 (sweeps/aa_seeds.yaml)"),
}


# ---------------------------------------------------------------------------------------------
# Estimates


@dataclass(frozen=True)
class Estimate:
    """A setting's mean of one metric with its confidence interval."""

    mean: float
    lo: float
    hi: float
    seeds: int
    units: int  # values over all seeds (e.g. seeds x chains)
    method: str
    df: float = float("nan")  # of the t interval (k - 1 with k seeds)
    chains: int = 0  # units per seed (the fewest, if seeds differ)

    def as_dict(self) -> dict:
        """Plain numbers for JSON."""
        return asdict(self)


@dataclass(frozen=True)
class Comparison:
    """A setting against the reference on one metric."""

    diff: float  # setting minus reference
    lo: float
    hi: float
    se: float
    p: float  # two-sided, before Holm
    df: float  # Welch-Satterthwaite (eq. 5), or the chains' df with one seed
    method: str  # "welch(seed means)", or "chains (1 seed)": no verdict about settings
    seeds_a: int = 0
    seeds_b: int = 0
    chains_a: int = 0  # chains per seed
    chains_b: int = 0
    p_holm: float = float("nan")
    verdict: str = ""
    detectable: float = float("nan")  # the difference this design finds with POWER
    alpha: float = ALPHA  # the level the verdict was read at (a sequential look's, eq. 7)

    @property
    def seed_level(self) -> bool:
        """Whether both arms have at least two seeds: a comparison of settings."""
        return self.seeds_a >= 2 and self.seeds_b >= 2

    def as_dict(self) -> dict:
        """Plain numbers for JSON."""
        return asdict(self)


def mean_std(values: Sequence[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (nan for fewer than two values)."""
    v = np.asarray(values, dtype=float)
    if v.size == 0:
        raise ValueError("mean_std: no values")
    return float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else float("nan")


def wilson(successes: int, n: int, level: float = LEVEL) -> tuple[float, float]:
    """Wilson's score interval of a success rate."""
    if n <= 0:
        raise ValueError("wilson: n must be > 0")
    z = _NORMAL.inv_cdf(0.5 + level / 2)
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def _arrays(groups: Groups) -> list[np.ndarray]:
    out = [np.asarray(g, dtype=float) for g in groups if len(g)]
    if not out:
        raise ValueError("no values to estimate from")
    return out


def _is_rate(arrays: list[np.ndarray]) -> bool:
    return all(np.isin(a, (0.0, 1.0)).all() for a in arrays)


@dataclass(frozen=True)
class _Seeds:
    """One setting's per-seed summary: what eq. 0-5 read."""

    means: np.ndarray  # ȳ_s
    var: float  # variance of one seed mean, eq. 0 (REML-truncated at the chains' share)
    chain_var: float  # sigma^2 / n: the chains' share of `var` (0 when unknown)
    chains: int

    @property
    def k(self) -> int:
        return self.means.size


def _seeds(arrays: list[np.ndarray]) -> _Seeds:
    means = np.array([a.mean() for a in arrays])
    within = [a.var(ddof=1) / a.size for a in arrays if a.size > 1]
    chain_var = float(np.mean(within)) if within else 0.0
    between = float(means.var(ddof=1)) if means.size > 1 else float("nan")
    # eq. 0: E[s^2] = tau^2 + sigma^2/n, unbiased, so the t test is exact; only seed means that
    # are all equal (s^2 = 0, discrete outcomes) fall back on the chains' share
    var = (between if between > 0 else chain_var) if means.size > 1 else chain_var
    return _Seeds(means, var, chain_var, min(a.size for a in arrays))


def estimate(groups: Groups, level: float = LEVEL, rate: bool | None = None) -> Estimate:
    """The mean of the seed means with a `level` t interval on k - 1 df (eq. 1-2); with one
    seed the chains' interval (Wilson's for a rate). `rate` says whether the values are
    successes (0/1); None: whether they all are 0 or 1. A rate's interval is never narrower
    than Wilson's over all its units, so identical outcomes never read as certainty."""
    arrays = _arrays(groups)
    values = np.concatenate(arrays)
    rate = _is_rate(arrays) if rate is None else rate
    s = _seeds(arrays)
    mean = float(s.means.mean())  # eq. 1
    k, units, q = s.k, values.size, 0.5 + level / 2
    if not rate and np.all(values == values[0]):
        return Estimate(mean, mean, mean, k, units, "no variation", float("nan"), s.chains)
    if k >= 2:
        df = k - 1.0
        half = t_ppf(q, df) * math.sqrt(s.var / k)  # eq. 2
        lo, hi, method = mean - half, mean + half, f"t(seed means, {k - 1} df)"
    elif rate:
        lo, hi = wilson(int(values.sum()), units, level)
        return Estimate(mean, lo, hi, 1, units, "1 seed: wilson(chains)", float("nan"), s.chains)
    else:
        df = units - 1.0
        half = t_ppf(q, df) * math.sqrt(values.var(ddof=1) / units) if units > 1 else float("inf")
        lo, hi, method = mean - half, mean + half, "1 seed: t(chains)"
    if rate:
        w_lo, w_hi = wilson(int(round(values.sum())), units, level)
        lo, hi = max(0.0, min(lo, w_lo)), min(1.0, max(hi, w_hi))
    return Estimate(mean, lo, hi, k, units, method, df, s.chains)


# ---------------------------------------------------------------------------------------------
# Comparisons


def _paired(a: list[np.ndarray], b: list[np.ndarray]) -> bool:
    return len(a) == len(b) and all(x.size == y.size for x, y in zip(a, b, strict=True))


def _chain_level(a: list[np.ndarray], b: list[np.ndarray], level: float) -> Comparison:
    """With one seed in an arm: the two trained policies compared on their chains (paired by
    chain when both ran the same ones), for information; never a verdict about settings."""
    q = 0.5 + level / 2
    x, y = np.concatenate(a), np.concatenate(b)
    diff = float(x.mean() - y.mean())
    if _paired(a, b):
        d = x - y
        se = float(d.std(ddof=1) / math.sqrt(d.size)) if d.size > 1 else float("nan")
        df = d.size - 1.0
    else:
        va, vb = x.var(ddof=1) / x.size if x.size > 1 else 0.0, y.var(ddof=1) / y.size if y.size > 1 else 0.0
        se = math.sqrt(va + vb)
        df = _welch_df(va, vb, x.size - 1, y.size - 1)
    p, lo, hi = _t_test(diff, se, df, q)
    return Comparison(diff, lo, hi, se, p, df, "chains (1 seed)", len(a), len(b),
                      min(v.size for v in a), min(v.size for v in b))


def _welch_df(va: float, vb: float, dfa: float, dfb: float) -> float:
    """Welch-Satterthwaite degrees of freedom (eq. 5)."""
    den = (va * va / dfa if dfa > 0 else 0.0) + (vb * vb / dfb if dfb > 0 else 0.0)
    return (va + vb) ** 2 / den if den > 0 else float(max(1.0, dfa + dfb))


def _t_test(diff: float, se: float, df: float, q: float) -> tuple[float, float, float]:
    """Two-sided p and the q-interval of `diff` with t(df) errors of size `se`."""
    if not math.isfinite(se) or math.isnan(df):
        return float("nan"), float("nan"), float("nan")
    if se == 0:  # no variation at all: only an exact tie is "no difference"
        return (1.0 if diff == 0 else 0.0), diff, diff
    half = t_ppf(q, df) * se
    return t_sf2(diff / se, df), diff - half, diff + half


def compare(groups: Groups, reference: Groups, level: float = LEVEL) -> Comparison:
    """`groups` minus `reference`: Welch's t on the per-seed means (eq. 3-5) when both have at
    least two seeds, else the chain-level comparison of the two trained policies (Holm, the
    verdict and the detectable size are filled by `verdicts`)."""
    a, b = _arrays(groups), _arrays(reference)
    if len(a) < 2 or len(b) < 2:
        return _chain_level(a, b, level)
    sa, sb = _seeds(a), _seeds(b)
    diff = float(sa.means.mean() - sb.means.mean())  # eq. 3
    va, vb = sa.var / sa.k, sb.var / sb.k
    se = math.sqrt(va + vb)  # eq. 4
    # eq. 5: balanced (equal seeds), the pooled t of the mixed model, exact, 2k - 2 df (its SE
    # equals eq. 4); unbalanced, Welch-Satterthwaite, whose df estimate is too small at k = 2
    df = sa.k + sb.k - 2.0 if sa.k == sb.k else _welch_df(va, vb, sa.k - 1, sb.k - 1)
    p, lo, hi = _t_test(diff, se, df, 0.5 + level / 2)
    return Comparison(diff, lo, hi, se, p, df, "welch(seed means)", sa.k, sb.k, sa.chains, sb.chains)


def holm(pvalues: Sequence[float]) -> list[float]:
    """Holm's step-down adjusted p-values, in the input order."""
    p = np.asarray(pvalues, dtype=float)
    m = p.size
    order = np.argsort(p, kind="stable")
    adjusted = np.empty(m)
    running = 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * p[i]))
        adjusted[i] = running
    return adjusted.tolist()


def detectable_difference(se: float, m: int = 1, alpha: float = ALPHA, power: float = POWER,
                          df: float = float("inf")) -> float:
    """The difference a two-sided t test at alpha / m on `df` df finds with `power`, given its
    SE (nan when the SE is 0: no variation was observed, so the size cannot be judged)."""
    if not math.isfinite(se) or se <= 0 or not df > 0:
        return float("nan")
    return (t_ppf(1 - alpha / (2 * max(1, m)), df) + t_ppf(power, df)) * se


def verdicts(raw: Mapping[str, Comparison], modes: str | Mapping[str, str] = "max",
             alpha: float = ALPHA, settled: Mapping[str, float] | None = None) -> dict[str, Comparison]:
    """THE verdict rule of every results table: Holm's step-down (eq. 6) over the seed-level
    comparisons, read at `alpha`; "better"/"worse" (by each one's mode: max or min) when its
    adjusted p < alpha, else "no detectable difference"; a comparison with one seed in an arm
    gets ONE_SEED. `settled` (sequential looks, eq. 7): comparisons decided at earlier looks,
    kept in the family with p 0 (rejected) or 1 (stopped for futility)."""
    settled = dict(settled or {})
    family = [name for name, c in raw.items() if c.seed_level]
    adjusted = holm([raw[n].p for n in family] + list(settled.values())) if family else []
    m = len(family) + len(settled)
    out = {}
    for name, c in raw.items():
        mode = modes if isinstance(modes, str) else modes[name]
        if mode not in ("max", "min"):
            raise ValueError(f"verdicts: mode of {name!r} must be 'max' or 'min', got {mode!r}")
        if not c.seed_level:
            out[name] = replace(c, verdict=ONE_SEED, alpha=alpha)
            continue
        p_holm = adjusted[family.index(name)]
        word = NO_DIFFERENCE
        if p_holm < alpha:
            word = "better" if (c.diff > 0) == (mode == "max") else "worse"
        out[name] = replace(c, p_holm=p_holm, verdict=word, alpha=alpha,
                            detectable=detectable_difference(c.se, m, alpha, POWER, c.df))
    return out


def compare_all(settings: dict[str, Groups], reference: str, mode: str = "max",
                alpha: float = ALPHA) -> dict[str, Comparison]:
    """Every setting but `reference` against it, judged by `verdicts` over the table."""
    if reference not in settings:
        raise ValueError(f"reference setting {reference!r} has no results (settings: {sorted(settings)})")
    raw = {name: compare(groups, settings[reference]) for name, groups in settings.items() if name != reference}
    return verdicts(raw, mode, alpha)


# ---------------------------------------------------------------------------------------------
# Design: seeds a verdict needs, sequential looks, futility


def seeds_needed(delta: float, tau: float, sigma: float, chains: int, m: int = 1,
                 alpha: float = ALPHA, power: float = POWER, most: int = 200) -> int | None:
    """The fewest seeds per setting for which Welch's test (eq. 3-5, df 2k - 2) finds a true
    difference `delta` with `power` at alpha / m, given the spreads; None above `most`."""
    var = tau * tau + sigma * sigma / max(1, chains)  # eq. 0
    for k in range(2, most + 1):
        if detectable_difference(math.sqrt(2 * var / k), m, alpha, power, 2.0 * k - 2) <= abs(delta):
            return k
    return None


def spread_of(groups_by_setting: Mapping[str, Groups]) -> tuple[float, float] | None:
    """(tau, sigma) pooled over the settings with at least two seeds (eq. 0, method of
    moments); None when no setting has two."""
    taus, sigmas = [], []
    for groups in groups_by_setting.values():
        arrays = _arrays(groups)
        if len(arrays) < 2 or min(a.size for a in arrays) < 2:
            continue
        s = _seeds(arrays)
        taus.append(max(0.0, float(s.means.var(ddof=1)) - s.chain_var))
        sigmas.append(float(np.mean([a.var(ddof=1) for a in arrays])))
    if not taus:
        return None
    return math.sqrt(float(np.mean(taus))), math.sqrt(float(np.mean(sigmas)))


def look_levels(looks: int, alpha: float = ALPHA, interim: float = INTERIM_ALPHA) -> list[float]:
    """The level of each planned look (eq. 7): `interim` before the last, the rest of alpha
    at the last, so that the levels sum to alpha (a Haybittle-Peto spending of alpha)."""
    if looks < 1:
        raise ValueError(f"look_levels: need at least one look, got {looks}")
    if (looks - 1) * interim >= alpha:
        raise ValueError(f"look_levels: {looks - 1} interim looks at {interim} spend all of alpha {alpha}")
    return [interim] * (looks - 1) + [alpha - (looks - 1) * interim]


def projected_se(groups: Groups, reference: Groups, chains: int) -> float:
    """The SE of the difference (eq. 4) if every seed had `chains` chains: tau^2 stays, the
    chains' share shrinks (eq. 0)."""
    total = 0.0
    for arrays in (_arrays(groups), _arrays(reference)):
        s = _seeds(arrays)
        tau2 = max(0.0, s.var - s.chain_var)
        total += (tau2 + s.chain_var * s.chains / chains) / s.k
    return math.sqrt(total)


def information_fraction(c: Comparison, se_final: float) -> float:
    """The share of the cap's information (1 / SE^2) that the looks so far hold (eq. 8)."""
    if not math.isfinite(c.se) or c.se <= 0:
        return 1.0
    return min(1.0, (se_final / c.se) ** 2)


def conditional_power(c: Comparison, se_final: float, level: float) -> float:
    """The chance that the test at the last look (level `level`) rejects, if the current
    trend holds (eq. 8); information fraction = (se_final / se now)^2."""
    if not c.seed_level or not math.isfinite(c.se) or c.se <= 0:
        return 0.0 if c.diff == 0 or not c.seed_level else 1.0
    frac = information_fraction(c, se_final)
    # the normal threshold, not t's: at 2-4 df the final SE is itself random, and t's
    # threshold with a fixed-SE drift stopped too many comparisons that later rejected
    z, crit = abs(c.diff) / c.se, t_ppf(1 - level / 2, math.inf)
    if frac >= 1.0 - 1e-9:
        return 1.0 if z >= crit else 0.0
    return _NORMAL.cdf((z / math.sqrt(frac) - crit) / math.sqrt(1.0 - frac))


# ---------------------------------------------------------------------------------------------
# Formatting


def fmt_estimate(e: Estimate, digits: int = 3) -> str:
    """`0.600 [0.48, 0.71]`, or `0.000 (no variation in 20)` when every unit was equal."""
    if e.method == "no variation":
        return f"{e.mean:.{digits}f} (no variation in {e.units})"
    return f"{e.mean:.{digits}f} [{e.lo:.2f}, {e.hi:.2f}]"


def fmt_diff(c: Comparison, digits: int = 3) -> str:
    """`+0.150 [+0.02, +0.28]`, and the t df of a seed-level interval: `(t 3.8 df)`."""
    text = f"{c.diff:+.{digits}f} [{c.lo:+.2f}, {c.hi:+.2f}]"
    return text + (f" (t {c.df:.1f} df)" if c.seed_level and math.isfinite(c.df) else "")


def fmt_p(p: float) -> str:
    """A p-value for a table."""
    return "-" if not math.isfinite(p) else ("<0.001" if p < 0.001 else f"{p:.3f}")
