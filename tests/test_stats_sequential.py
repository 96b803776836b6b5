"""Sequential evaluation's stopping rule (platform/eval/sequential.py): pure, deterministic,
and each setting says why it stopped."""

from __future__ import annotations

import numpy as np
import pytest

from platform import stats
from platform.eval.sequential import plan, planned_looks


def _setting(mean: float, seeds: int, chains: int, seed: int, tau: float = 0.35) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [mean + tau * rng.standard_normal() + 1.3 * rng.standard_normal(chains) for _ in range(seeds)]


def test_looks_are_every_round_up_to_the_cap():
    assert planned_looks(10, 50) == [10, 20, 30, 40, 50] and planned_looks(20, 50) == [20, 40, 50]
    with pytest.raises(ValueError, match="round_chains"):
        planned_looks(0, 50)


def test_before_the_first_round_everything_continues():
    p = plan({"ref": _setting(1.4, 3, 5, 0), "a": _setting(1.4, 3, 5, 1)}, "ref")
    assert p.reached == 0 and p.next_chains == 10 and p.go_on() == ["ref", "a"]


def test_a_clear_difference_is_decided_early_and_identical_noise_stops_as_futile():
    settings = {"ref": _setting(1.0, 3, 50, 0, tau=0.02), "big": _setting(4.0, 3, 50, 1, tau=0.02),
                "same": _setting(1.0, 3, 50, 2, tau=0.8)}
    p = plan(settings, "ref")
    assert p.settings["big"].reason == "decided: better" and p.settings["big"].chains < 50
    assert p.settings["same"].reason == "futile" and p.settings["same"].chains < 50
    assert p.settings["ref"].reason == "decided" and p.next_chains is None and p.saving() > 0.3
    assert p.comparisons["big"].alpha == stats.INTERIM_ALPHA  # rejected at an interim look's level
    # pure: the same outcomes give the same stopping point; more chains after it change nothing
    again = plan({k: [g[: p.settings[k].chains] for g in v] for k, v in settings.items()}, "ref")
    assert again.settings == p.settings


def test_an_open_comparison_runs_to_the_cap_and_one_seed_runs_to_the_cap_too():
    close = {"ref": _setting(1.4, 5, 50, 3, tau=0.05), "near": _setting(1.75, 5, 50, 4, tau=0.05)}
    p = plan(close, "ref", futility=0.0)  # no futility: only the cap stops it
    assert p.settings["near"].reason in ("cap", "decided: better") and p.settings["ref"].go_on is False
    # one seed: no verdict about settings, but more chains still tell the two policies apart
    one_seed = {"ref": _setting(1.4, 1, 50, 5), "a": _setting(3.0, 1, 50, 6)}
    early = plan({k: [g[:20] for g in v] for k, v in one_seed.items()}, "ref")
    assert early.go_on() == ["ref", "a"] and early.next_chains == 30
    one = plan(one_seed, "ref")
    assert one.settings["a"].reason == "cap: 1 seed" and one.settings["a"].chains == 50
    assert one.settings["ref"].reason == "cap" and one.next_chains is None and one.saving() == 0.0
    assert one.comparisons["a"].verdict == stats.ONE_SEED


def test_a_missing_reference_names_the_settings():
    with pytest.raises(ValueError, match="reference setting 'x'.*'a'"):
        plan({"a": _setting(1, 2, 10, 0)}, "x")
