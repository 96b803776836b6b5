"""Sequential evaluation, the statistical part: which settings of a table go on evaluating.

Chains run in rounds of `round_chains` per seed, up to `max_chains` per seed; the planned
looks are after each round. At a look every open comparison (a setting against the
reference) is judged by the one verdict rule, `platform.stats.verdicts`, at the look's level
(docs/statistics.md, eq. 7: the levels sum to alpha, so the error rate holds over all looks),
with the comparisons decided earlier kept in Holm's family. An open comparison that is not
rejected stops for futility when its conditional power at the cap is below
`platform.stats.FUTILITY` (eq. 8): mostly because the between-seed variance already
dominates, so more chains cannot change its verdict. A setting stops when all its
comparisons are decided (the reference: when all of the table's are).

`plan` is a pure function of the chain outcomes so far: it replays every look on the first
n chains of each seed, so the same outcomes give the same stopping point, whoever computed
them and with how many workers, and a results table can replay it from the chains alone.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from platform import stats


@dataclass(frozen=True)
class SettingState:
    """Whether a setting goes on evaluating, why it stopped, and its chains per seed so far."""

    go_on: bool
    reason: str  # "open", "decided: better", "decided: worse", "futile", "cap", "cap: 1 seed", "decided"
    chains: int  # chains per seed that the looks used (at its stop, for a stopped setting)


@dataclass(frozen=True)
class Plan:
    """The state after the looks the data allows, and what to evaluate next."""

    looks: list[int]  # planned chains per seed at each look
    reached: int  # chains per seed of the last look made (0: none yet)
    next_chains: int | None  # chains per seed to reach before the next look; None: all stopped
    settings: dict[str, SettingState]
    comparisons: dict[str, stats.Comparison] = field(default_factory=dict)  # at their deciding look
    seeds: dict[str, int] = field(default_factory=dict)

    def go_on(self) -> list[str]:
        """The settings to evaluate in the next round."""
        return [name for name, s in self.settings.items() if s.go_on]

    def saving(self) -> float:
        """The share of the fixed design's chains (every seed to max_chains) not run, if the
        stopped settings stop where they are and the open ones run to the cap."""
        cap = self.looks[-1]
        used = sum(self.seeds[n] * (cap if s.go_on else s.chains) for n, s in self.settings.items())
        total = sum(self.seeds[n] * cap for n in self.settings)
        return 1.0 - used / total if total else 0.0


def planned_looks(round_chains: int, max_chains: int) -> list[int]:
    """Chains per seed at each planned look: every `round_chains`, the last at `max_chains`."""
    if round_chains < 1 or max_chains < 1:
        raise ValueError(f"sequential: round_chains ({round_chains}) and max_chains ({max_chains}) must be >= 1")
    n = math.ceil(max_chains / round_chains)
    return [min(j * round_chains, max_chains) for j in range(1, n + 1)]


def plan(settings: Mapping[str, stats.Groups], reference: str, mode: str = "max", round_chains: int = 10,
         max_chains: int = 50, alpha: float = stats.ALPHA, interim: float = stats.INTERIM_ALPHA,
         futility: float = stats.FUTILITY, futility_info: float = stats.FUTILITY_INFO) -> Plan:
    """Replay the looks on `settings` (label -> per seed, the chain outcomes in the order they
    ran) and say which settings continue and why each stopped."""
    if reference not in settings:
        raise ValueError(f"sequential: reference setting {reference!r} has no results (settings: {sorted(settings)})")
    looks = planned_looks(round_chains, max_chains)
    levels = stats.look_levels(len(looks), alpha, interim)
    arrays = {name: [np.asarray(g, dtype=float) for g in groups if len(g)] for name, groups in settings.items()}
    for name, seeds in arrays.items():
        if not seeds:
            raise ValueError(f"sequential: setting {name!r} has no chain outcomes")
    have = {name: min(a.size for a in seeds) for name, seeds in arrays.items()}
    open_ = [name for name in settings if name != reference]
    settled: dict[str, float] = {}
    decided: dict[str, tuple[str, int]] = {}
    comparisons: dict[str, stats.Comparison] = {}
    reached = 0
    for j, (n, level) in enumerate(zip(looks, levels, strict=True)):
        if not open_ or any(have[name] < n for name in [reference, *open_]):
            break
        reached = n
        ref = [a[:n] for a in arrays[reference]]
        raw = {name: stats.compare([a[:n] for a in arrays[name]], ref) for name in open_}
        judged = stats.verdicts(raw, mode, level, settled)
        for name in list(open_):
            c = judged[name]
            comparisons[name] = c
            if c.verdict in ("better", "worse"):
                reason, settled[name] = f"decided: {c.verdict}", 0.0
            elif not c.seed_level:
                # no verdict about settings, but more chains still tell the two trained
                # policies apart: a 1-seed comparison runs to the cap
                if j < len(looks) - 1:
                    continue
                reason = "cap: 1 seed"
            elif j == len(looks) - 1:
                reason = "cap"
            else:
                se_cap = stats.projected_se([a[:n] for a in arrays[name]], ref, looks[-1])
                if (stats.information_fraction(c, se_cap) < futility_info
                        or stats.conditional_power(c, se_cap, levels[-1]) >= futility):
                    continue
                reason, settled[name] = "futile", 1.0
            decided[name] = (reason, n)
            open_.remove(name)
    if len(settings) == 1:  # nothing to compare: the reference alone runs to the cap
        reached = max([n for n in looks if n <= have[reference]], default=0)
    states = {}
    for name in settings:
        if name == reference:
            done = reached == looks[-1] if len(settings) == 1 else (not open_ and reached > 0)
            reason = "open" if not done else ("cap" if reached == looks[-1] else "decided")
            states[name] = SettingState(not done, reason, reached)
        elif name in decided:
            states[name] = SettingState(False, *decided[name])
        else:
            states[name] = SettingState(True, "open", reached)
    later = [n for n in looks if n > reached]
    next_chains = later[0] if later and any(s.go_on for s in states.values()) else None
    return Plan(looks, reached, next_chains, states, comparisons, {n: len(a) for n, a in arrays.items()})
