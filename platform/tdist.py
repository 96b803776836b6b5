"""Student's t distribution in the standard library (docs/statistics.md, eq. 9): the CDF from
the regularised incomplete beta by its continued fraction, the quantile by Newton steps kept in
a bracket. Here so that platform/stats.py needs no scipy (not a dependency of the project)."""

from __future__ import annotations

import math
from statistics import NormalDist

_NORMAL = NormalDist()


def _betacf(a: float, b: float, x: float) -> float:
    """The continued fraction of the incomplete beta function (modified Lentz)."""
    tiny, eps = 1e-300, 1e-15
    qab, qap, qam = a + b, a + 1.0, a - 1.0
    c, d = 1.0, 1.0 - qab * x / qap
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 1000):
        m2 = 2 * m
        for aa in (m * (b - m) * x / ((qam + m2) * (a + m2)),
                   -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2))):
            d = 1.0 + aa * d
            d = 1.0 / (d if abs(d) > tiny else tiny)
            c = 1.0 + aa / c
            c = c if abs(c) > tiny else tiny
            delta = d * c
            h *= delta
        if abs(delta - 1.0) < eps:
            break
    return h


def betainc(a: float, b: float, x: float) -> float:
    """The regularised incomplete beta function I_x(a, b)."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    front = math.exp(math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b)
                     + a * math.log(x) + b * math.log1p(-x))
    if x < (a + 1.0) / (a + b + 2.0):
        return front * _betacf(a, b, x) / a
    return 1.0 - front * _betacf(b, a, 1.0 - x) / b


def t_cdf(x: float, df: float) -> float:
    """P(T <= x) for Student's t with `df` degrees of freedom (normal for infinite df)."""
    if not math.isfinite(df) or df > 1e7:
        return _NORMAL.cdf(x)
    if math.isinf(x):
        return 1.0 if x > 0 else 0.0
    tail = 0.5 * betainc(df / 2.0, 0.5, df / (df + x * x))
    return 1.0 - tail if x > 0 else tail


def t_sf2(x: float, df: float) -> float:
    """Two-sided tail P(|T| >= |x|), exact in the far tail (no 1 - cdf cancellation)."""
    if math.isinf(x):
        return 0.0
    if not math.isfinite(df) or df > 1e7:
        return 2.0 * _NORMAL.cdf(-abs(x))
    return betainc(df / 2.0, 0.5, df / (df + x * x))


def t_ppf(q: float, df: float) -> float:
    """The q-quantile of Student's t with `df` degrees of freedom."""
    if not 0.0 < q < 1.0:
        raise ValueError(f"t_ppf: q must be in (0, 1), got {q}")
    if not math.isfinite(df) or df > 1e7:
        return _NORMAL.inv_cdf(q)
    if q < 0.5:
        return -t_ppf(1.0 - q, df)
    if q == 0.5:
        return 0.0
    if df == 1.0:
        return math.tan(math.pi * (q - 0.5))
    if df == 2.0:
        return (2 * q - 1) / math.sqrt(2 * q * (1 - q))
    z = _NORMAL.inv_cdf(q)
    # start: the Cornish-Fisher expansion (Abramowitz & Stegun 26.7.5), then Newton steps kept
    # inside a bracket by bisection
    x = z + (z ** 3 + z) / (4 * df) + (5 * z ** 5 + 16 * z ** 3 + 3 * z) / (96 * df * df)
    lo, hi = 0.0, math.inf
    log_norm = math.lgamma((df + 1) / 2) - math.lgamma(df / 2) - 0.5 * math.log(df * math.pi)
    for _ in range(200):
        f = t_cdf(x, df) - q
        if f > 0:
            hi = x
        else:
            lo = x
        pdf = math.exp(log_norm - (df + 1) / 2 * math.log1p(x * x / df))
        step = x - f / pdf if pdf > 0 else math.nan
        if abs(step - x) <= 1e-12 * max(1.0, abs(x)):
            return step
        x = step if lo < step < hi else (0.5 * (lo + hi) if math.isfinite(hi) else 2.0 * x + 1.0)
    return x
