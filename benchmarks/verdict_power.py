"""The verdict rule's error rates on synthetic chain outcomes (no training): the A/A false-positive
rate of "better"/"worse" and the power against avg_len differences of 0.3, 0.5 and 1.0, per
seeds x chains, the old within-seed permutation rule's A/A rate beside the new one's, and what
sequential evaluation saves (docs/statistics.md).

    python -m benchmarks.verdict_power [--reps 1000] [--seed 0]

The outcomes follow the play table's measured spreads (platform.stats.SPREADS["eval/avg_len"]):
each trained policy (seed) has a success probability per instruction p_s, logit-normal across
seeds so that the seed means' SD is tau; a chain runs instructions until the first failure, at
most `horizon` (its length is the chain's value), which gives the chain-level SD.
"""

from __future__ import annotations

import argparse
import math
import time
from statistics import NormalDist

import numpy as np

from platform import stats
from platform.eval import sequential as seq

_GRID = np.array([NormalDist().inv_cdf((i + 0.5) / 4001) for i in range(4001)])  # N(0, 1) quantiles


def _mean_length(p: np.ndarray, horizon: int) -> np.ndarray:
    """E[chain length] for success probability p: sum over i of p^i, i = 1..horizon."""
    return sum(p ** i for i in range(1, horizon + 1))


def _population(centre: float, omega: float, horizon: int) -> tuple[float, float]:
    """Mean and SD over seeds of the mean chain length when logit p_s ~ N(centre, omega^2)."""
    m = _mean_length(1 / (1 + np.exp(-(centre + omega * _GRID))), horizon)
    return float(m.mean()), float(m.std())


def _solve(f, lo: float, hi: float, target: float) -> float:
    """x in [lo, hi] with f(x) = target, f increasing (bisection)."""
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if f(mid) < target else (lo, mid)
    return 0.5 * (lo + hi)


def success_model(spread: stats.Spread, delta: float = 0.0) -> tuple[float, float]:
    """(centre, omega) of logit p_s giving seed means of mean spread.mean + delta and SD tau."""
    centre = 0.0
    omega = 0.3
    for _ in range(4):  # the two conditions barely interact; a few rounds settle both
        centre = _solve(lambda c, w=omega: _population(c, w, spread.horizon)[0], -8, 8, spread.mean + delta)
        omega = _solve(lambda w, c=centre: _population(c, w, spread.horizon)[1], 1e-6, 5, spread.tau)
    return centre, omega


def simulate(rng: np.random.Generator, reps: int, seeds: int, chains: int, spread: stats.Spread,
             delta: float = 0.0) -> np.ndarray:
    """Chain lengths, shape (reps, seeds, chains), of one setting whose population mean is
    spread.mean + delta."""
    centre, omega = success_model(spread, delta)
    p = 1 / (1 + np.exp(-(centre + omega * rng.standard_normal((reps, seeds, 1)))))
    lengths = rng.geometric(1 - np.broadcast_to(p, (reps, seeds, chains))) - 1  # successes before a failure
    return np.minimum(lengths, spread.horizon).astype(float)


def new_rule(a: np.ndarray, b: np.ndarray, alpha: float = stats.ALPHA) -> str:
    """The platform's verdict of `a` against `b` (each seeds x chains)."""
    return stats.compare_all({"a": list(a), "b": list(b)}, "b", "max", alpha)["a"].verdict


def old_within_seed_rule(a: np.ndarray, b: np.ndarray, rng: np.random.Generator, n_perm: int = 2000,
                         alpha: float = stats.ALPHA) -> str:
    """The rule before the seed-level one (before 2026-12-25), kept here only to measure it: a permutation test flipping
    the signs of paired chain differences within each seed (the trained policies held fixed)."""
    d = (a - b).ravel()
    if not np.any(d):
        return stats.NO_DIFFERENCE
    signs = rng.choice(np.array([-1.0, 1.0]), size=(n_perm, d.size))
    p = (1 + np.sum(np.abs((signs * d).mean(axis=1)) >= abs(d.mean()) - 1e-12)) / (n_perm + 1)
    if p >= alpha:
        return stats.NO_DIFFERENCE
    return "better" if d.mean() > 0 else "worse"


def rejects(verdict: str) -> bool:
    """Whether a verdict claims a difference."""
    return verdict in ("better", "worse")


def fixed_rates(rng: np.random.Generator, reps: int, seeds: int, chains: int, spread: stats.Spread,
                delta: float) -> float:
    """Share of reps in which the new rule says better/worse (A/A when delta = 0)."""
    a = simulate(rng, reps, seeds, chains, spread, delta)
    b = simulate(rng, reps, seeds, chains, spread)
    return float(np.mean([rejects(new_rule(a[r], b[r])) for r in range(reps)]))


def sequential_run(a: np.ndarray, b: np.ndarray, round_chains: int, max_chains: int) -> tuple[str, float]:
    """Run the sequential design on one pair (all max_chains outcomes drawn up front, revealed
    a round at a time): the verdict and the mean chains per seed it used over both settings."""
    n = round_chains
    while True:
        p = seq.plan({"a": list(a[:, :n]), "b": list(b[:, :n])}, "b", "max", round_chains, max_chains)
        if p.next_chains is None:
            used = np.mean([p.settings["a"].chains, p.settings["b"].chains])
            return p.comparisons["a"].verdict, float(used)
        n = p.next_chains


def main(argv: list[str] | None = None) -> int:
    """Print the tables."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--reps", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    spread = stats.SPREADS["eval/avg_len"]
    rng = np.random.default_rng(args.seed)
    t0 = time.time()
    print(f"Spreads: avg_len mean {spread.mean}, between-seed SD tau {spread.tau}, chains of "
          f"{spread.horizon} ({spread.source}); {args.reps} replications per cell, RNG seed {args.seed}.")
    sims = simulate(rng, 20000, 1, 50, spread)
    print(f"Simulated chain-level SD: {sims.std():.2f}; seed-mean SD at 50 chains: "
          f"{simulate(rng, 4000, 1, 50, spread).mean(axis=2).std():.2f}\n")
    mc = 2 * math.sqrt(stats.ALPHA * (1 - stats.ALPHA) / args.reps)
    print(f"A/A false-positive rate (alpha {stats.ALPHA}; +-{mc:.3f} is 2 Monte-Carlo SE) and power, "
          f"fixed design")
    print("| seeds | chains/seed | A/A old rule | A/A new rule | power Δ 0.3 | power Δ 0.5 | power Δ 1.0 |")
    print("|---|---|---|---|---|---|---|")
    for seeds in (1, 2, 3, 5):
        for chains in (10, 20, 50, 100):
            a, b = simulate(rng, args.reps, seeds, chains, spread), simulate(rng, args.reps, seeds, chains, spread)
            old = np.mean([rejects(old_within_seed_rule(a[r], b[r], rng)) for r in range(args.reps)])
            new = np.mean([rejects(new_rule(a[r], b[r])) for r in range(args.reps)])
            power = [fixed_rates(rng, args.reps, seeds, chains, spread, d) for d in (0.3, 0.5, 1.0)]
            print(f"| {seeds} | {chains} | {old:.3f} | {new:.3f} | " + " | ".join(f"{x:.3f}" for x in power) + " |")
    print(f"\nSequential (rounds of 10 chains per seed, cap 50) vs fixed (50), {args.reps} pairs each")
    print("| seeds | Δ | fixed: better/worse | sequential: better/worse | mean chains/seed | saving |")
    print("|---|---|---|---|---|---|")
    for seeds in (2, 3, 5):
        for delta in (0.0, 0.3, 0.5, 1.0):
            a = simulate(rng, args.reps, seeds, 50, spread, delta)
            b = simulate(rng, args.reps, seeds, 50, spread)
            fixed = np.mean([rejects(new_rule(a[r], b[r])) for r in range(args.reps)])
            runs = [sequential_run(a[r], b[r], 10, 50) for r in range(args.reps)]
            rate = np.mean([rejects(v) for v, _ in runs])
            used = float(np.mean([u for _, u in runs]))
            print(f"| {seeds} | {delta} | {fixed:.3f} | {rate:.3f} | {used:.1f} | {1 - used / 50:.0%} |")
    print(f"\n({time.time() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
