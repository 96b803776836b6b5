"""The statistics of every results table: estimates with confidence intervals, comparisons
against a reference with p-values and Holm's correction, and the smallest detectable effect.

An evaluation yields one value per unit (a CALVIN chain's length, whether a LIBERO episode
succeeded) for each metric; a setting's values are grouped by training seed. Two sources of
noise are in them: which policy training produced (the seed) and which chains it was scored
on. So:
- a setting's mean gets a 95 % interval from a hierarchical bootstrap that resamples seeds,
  then units within each drawn seed; with one seed, a rate (values 0/1) gets Wilson's score
  interval and any other metric a bootstrap over its units. A rate's interval is never
  narrower than Wilson's over all its units (the bootstrap of identical values has no width:
  20 failed chains are not a certain 0); a count whose units are all equal says so
  ("no variation") instead of printing a zero-width interval;
- a difference to the reference setting gets the same bootstrap, paired unit by unit when
  both settings were scored on the same chains (equal seeds and unit counts: the sweep's
  trials share `eval.seed`, hence their chains), and a p-value from a permutation test that
  flips the sign of paired differences (or permutes labels, unpaired) within each seed. The
  p-value therefore treats the trained policies as given, while the interval also carries
  seed-to-seed variation;
- Holm's step-down correction adjusts the p-values of one table's comparisons; a row's
  verdict is "better"/"worse" when its adjusted p < alpha, else "no detectable difference";
- the detectable difference is (z_{1 - alpha/2m} + z_power) x SE of the difference: an effect
  of that size would be found with the given power at the strictest Holm threshold.

Only numpy and the standard library: results of any benchmark, from sweeps, pipelines and
reports, go through here.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from statistics import NormalDist

import numpy as np

Groups = Sequence[Sequence[float]]  # per seed, the per-unit values of one metric
LEVEL = 0.95
ALPHA = 0.05
POWER = 0.8
N_BOOT = 4000
N_PERM = 10_000


@dataclass(frozen=True)
class Estimate:
    """A setting's mean of one metric with its confidence interval."""

    mean: float
    lo: float
    hi: float
    seeds: int
    units: int  # values over all seeds (e.g. seeds x chains)
    method: str

    def as_dict(self) -> dict:
        """Plain numbers for JSON."""
        return asdict(self)


@dataclass(frozen=True)
class Comparison:
    """A setting against the reference on one metric."""

    diff: float  # setting minus reference
    lo: float
    hi: float
    se: float  # bootstrap standard error of the difference
    p: float  # permutation test, two-sided
    paired: bool
    p_holm: float = float("nan")
    verdict: str = ""
    detectable: float = float("nan")  # the difference this design finds with POWER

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
    z = NormalDist().inv_cdf(0.5 + level / 2)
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


def _bootstrap(sets: list[list[np.ndarray]], rng: np.random.Generator, n_boot: int) -> list[np.ndarray]:
    """Hierarchical bootstrap means (seeds drawn, then units within each drawn seed) of each set
    of per-seed arrays, with the same draws for every set: paired sets must have equal seed and
    unit counts; an unpaired one is bootstrapped alone."""
    k = len(sets[0])
    seed_idx = rng.integers(0, k, size=(n_boot, k)) if k > 1 else np.zeros((n_boot, 1), dtype=int)
    totals = [np.zeros(n_boot) for _ in sets]
    counts = np.zeros(n_boot)
    for j in range(seed_idx.shape[1]):
        for s in range(k):
            rows = np.nonzero(seed_idx[:, j] == s)[0]
            if rows.size == 0:
                continue
            n = sets[0][s].size
            idx = rng.integers(0, n, size=(rows.size, n))
            for total, arrays in zip(totals, sets, strict=True):
                total[rows] += arrays[s][idx].sum(axis=1)
            counts[rows] += n
    return [total / counts for total in totals]


def estimate(groups: Groups, level: float = LEVEL, n_boot: int = N_BOOT, seed: int = 0,
             rate: bool | None = None) -> Estimate:
    """The mean over all units with a `level` interval (see the module docstring). `rate`
    says whether the values are successes (0/1); None: whether they all are 0 or 1."""
    arrays = _arrays(groups)
    values = np.concatenate(arrays)
    mean = float(values.mean())
    if rate is None:
        rate = _is_rate(arrays)
    if rate:
        lo, hi = wilson(int(values.sum()), values.size, level)
        if len(arrays) == 1:
            return Estimate(mean, lo, hi, 1, values.size, "wilson")
    if not rate and np.all(values == values[0]):
        return Estimate(mean, mean, mean, len(arrays), values.size, "no variation")
    (boots,) = _bootstrap([arrays], np.random.default_rng(seed), n_boot)
    q = (1 - level) / 2
    b_lo, b_hi = float(np.quantile(boots, q)), float(np.quantile(boots, 1 - q))
    method = "bootstrap(seeds, units)" if len(arrays) > 1 else "bootstrap(units)"
    if rate:  # never narrower than Wilson over the pooled units
        return Estimate(mean, min(b_lo, lo), max(b_hi, hi), len(arrays), values.size, method + "+wilson")
    return Estimate(mean, b_lo, b_hi, len(arrays), values.size, method)


def _paired(a: list[np.ndarray], b: list[np.ndarray]) -> bool:
    return len(a) == len(b) and all(x.size == y.size for x, y in zip(a, b, strict=True))


def permutation_p(groups: Groups, reference: Groups, n_perm: int = N_PERM, seed: int = 0) -> tuple[float, bool]:
    """Two-sided p-value of "the mean difference is 0" and whether the test was paired.

    Paired: the sign of each unit's difference is flipped at random, within each seed.
    Unpaired: the two settings' values are relabelled at random (within each seed when both
    have the same seeds, else overall)."""
    a, b = _arrays(groups), _arrays(reference)
    rng = np.random.default_rng(seed)
    if _paired(a, b):
        d = np.concatenate([x - y for x, y in zip(a, b, strict=True)])
        observed = abs(d.mean())
        if not np.any(d):
            return 1.0, True
        signs = rng.choice(np.array([-1.0, 1.0]), size=(n_perm, d.size))
        stats = np.abs((signs * d).mean(axis=1))
        return float((1 + np.sum(stats >= observed - 1e-12)) / (n_perm + 1)), True
    strata = list(zip(a, b, strict=True)) if len(a) == len(b) else [(np.concatenate(a), np.concatenate(b))]
    pooled = [np.concatenate([x, y]) for x, y in strata]
    n_a = sum(x.size for x, _ in strata)
    n_b = sum(y.size for _, y in strata)
    observed = abs(sum(x.sum() for x, _ in strata) / n_a - sum(y.sum() for _, y in strata) / n_b)
    hits = 0
    for _ in range(n_perm):
        sa = sb = 0.0
        for (x, _), p in zip(strata, pooled, strict=True):
            perm = rng.permutation(p)
            sa += perm[: x.size].sum()
            sb += perm[x.size:].sum()
        hits += abs(sa / n_a - sb / n_b) >= observed - 1e-12
    return float((1 + hits) / (n_perm + 1)), False


def compare(groups: Groups, reference: Groups, level: float = LEVEL, n_boot: int = N_BOOT,
            n_perm: int = N_PERM, seed: int = 0) -> Comparison:
    """`groups` minus `reference`: the difference, its bootstrap interval and SE, and the
    permutation p-value (Holm, verdict and detectable size are filled by `compare_all`)."""
    a, b = _arrays(groups), _arrays(reference)
    diff = float(np.concatenate(a).mean() - np.concatenate(b).mean())
    rng = np.random.default_rng(seed)
    if _paired(a, b):
        boot_a, boot_b = _bootstrap([a, b], rng, n_boot)
    else:
        (boot_a,), (boot_b,) = _bootstrap([a], rng, n_boot), _bootstrap([b], rng, n_boot)
    boots = boot_a - boot_b
    q = (1 - level) / 2
    p, paired = permutation_p(a, b, n_perm, seed)
    return Comparison(diff, float(np.quantile(boots, q)), float(np.quantile(boots, 1 - q)),
                      float(boots.std(ddof=1)), p, paired)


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


def detectable_difference(se: float, m: int = 1, alpha: float = ALPHA, power: float = POWER) -> float:
    """The difference a two-sided test at alpha / m finds with `power`, given its SE (nan when
    the SE is 0: no variation was observed, so the size cannot be judged)."""
    if not math.isfinite(se) or se <= 0:
        return float("nan")
    z = NormalDist()
    return (z.inv_cdf(1 - alpha / (2 * max(1, m))) + z.inv_cdf(power)) * se


def verdict(c: Comparison, mode: str = "max", alpha: float = ALPHA) -> str:
    """"better", "worse" or "no detectable difference" from the Holm-adjusted p-value."""
    if not c.p_holm < alpha:
        return "no detectable difference"
    good = c.diff > 0 if mode == "max" else c.diff < 0
    return "better" if good else "worse"


def compare_all(settings: dict[str, Groups], reference: str, mode: str = "max", alpha: float = ALPHA,
                seed: int = 0) -> dict[str, Comparison]:
    """Every setting but `reference` against it, with Holm's correction over the table."""
    if reference not in settings:
        raise ValueError(f"reference setting {reference!r} has no results (settings: {sorted(settings)})")
    raw = {name: compare(groups, settings[reference], seed=seed)
           for name, groups in settings.items() if name != reference}
    adjusted = holm([c.p for c in raw.values()]) if raw else []
    m = len(raw)
    out = {}
    for (name, c), p_holm in zip(raw.items(), adjusted, strict=True):
        c = Comparison(**{**asdict(c), "p_holm": p_holm, "detectable": detectable_difference(c.se, m, alpha)})
        out[name] = Comparison(**{**asdict(c), "verdict": verdict(c, mode, alpha)})
    return out


def fmt_estimate(e: Estimate, digits: int = 3) -> str:
    """`0.600 [0.48, 0.71]`, or `0.000 (no variation in 20)` when every unit was equal."""
    if e.method == "no variation":
        return f"{e.mean:.{digits}f} (no variation in {e.units})"
    return f"{e.mean:.{digits}f} [{e.lo:.2f}, {e.hi:.2f}]"


def fmt_diff(c: Comparison, digits: int = 3) -> str:
    """`+0.150 [0.02, 0.28]`."""
    return f"{c.diff:+.{digits}f} [{c.lo:+.2f}, {c.hi:+.2f}]"


def fmt_p(p: float) -> str:
    """A p-value for a table."""
    return "-" if not math.isfinite(p) else ("<0.001" if p < 0.001 else f"{p:.3f}")
