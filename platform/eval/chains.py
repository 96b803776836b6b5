"""Instruction chains for the CALVIN protocol: CALVIN's official sequences or play-table ones.

Two generators, chosen by `eval.sequences`:
- "official": CALVIN's own `get_sequences` (platform/calvin/sequences.py; docs/calvin.md,
  "Evaluation-sequence generator"),
  the same 1000 (initial state, 5 tasks) pairs every CALVIN paper reports on. Each chain's scene
  seed is CALVIN's FNV-1 hash of its initial state (docs/calvin.md, "Scene reset from a symbolic state"), so a simulator that places
  blocks from the seed reproduces CALVIN's initial scenes.
- "playtable": the foundation's generator for the play table's own task set: a seeded valid
  symbolic state, then each next task drawn among those applicable whose family differs from
  the previous task's.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from platform.calvin import rules as R
from platform.calvin import sequences as CS

SEQUENCE_MODES = ("official", "playtable")


@dataclass(frozen=True)
class Chain:
    """One evaluation chain: an initial symbolic state, its tasks, and a seed for the scene."""

    index: int
    initial_state: dict
    tasks: tuple[str, ...]
    seed: int


def generate_chains(num_chains: int, chain_length: int, seed: int,
                    task_set: str = "articulated") -> list[Chain]:
    """`num_chains` play-table chains over its `task_set` ("articulated": the 8 drawer, slider
    and light tasks from 16 states; "all": 34 tasks from CALVIN's 192 states); the same
    arguments always give the same chains."""
    from platform.envs.playtable import tasks as T

    if task_set == "articulated":
        initial_states = R.articulated_states()
    else:
        initial_states = R.initial_states()
    task_names = T.task_set(task_set)
    chains = []
    for i in range(num_chains):
        rng = np.random.default_rng([seed, i])
        state = dict(initial_states[rng.integers(len(initial_states))])
        start = dict(state)
        seq: list[str] = []
        for _ in range(chain_length):
            # CALVIN's feasibility rule: exactly one symbolic rule of the task matches
            options = [
                t for t in task_names
                if len(R.matching_rules(state, t)) == 1
                and (not seq or T.TASK_SPECS[t].category != T.TASK_SPECS[seq[-1]].category)
            ]
            if not options:
                raise RuntimeError(f"chain {i}: no applicable task after {seq} from {start}")
            task = options[rng.integers(len(options))]
            seq.append(task)
            state = R.apply_task(state, task)
        chains.append(Chain(i, start, tuple(seq), int(rng.integers(2**31 - 1))))
    return chains


def official_chains(num_chains: int = 1000, chain_length: int = 5,
                    cache_dir: str | Path | None = None) -> list[Chain]:
    """CALVIN's `get_sequences(num_chains)` as chains (the first `chain_length` tasks of each).

    Generation costs tens of seconds for 1000 chains; with `cache_dir` the result is stored
    there as JSON (written atomically) and reused.
    """
    if not 1 <= chain_length <= CS.SEQUENCE_LENGTH:
        raise ValueError(f"official CALVIN chains have {CS.SEQUENCE_LENGTH} tasks; chain_length "
                         f"must be in [1, {CS.SEQUENCE_LENGTH}], got {chain_length}")
    pairs = _cached_sequences(num_chains, Path(cache_dir) if cache_dir else None)
    return [Chain(i, dict(state), tuple(tasks[:chain_length]), CS.initial_condition_seed(state))
            for i, (state, tasks) in enumerate(pairs)]


def _cached_sequences(num: int, cache_dir: Path | None) -> list[tuple[dict, tuple[str, ...]]]:
    """get_sequences(num) through an optional JSON cache keyed by the count."""
    path = cache_dir / f"calvin_sequences_{num}.json" if cache_dir else None
    if path is not None and path.is_file():
        try:
            data = json.loads(path.read_text())
            if data.get("version") == 1 and len(data["sequences"]) == num:
                return [(dict(s), tuple(t)) for s, t in data["sequences"]]
        except (ValueError, KeyError, TypeError):
            pass  # unreadable cache: regenerate and overwrite it
    pairs = CS.get_sequences(num)
    if path is not None:
        from platform.files import atomic_write_text

        atomic_write_text(path, json.dumps(
            {"version": 1, "sequences": [[s, list(t)] for s, t in pairs]}))
    return pairs


def make_chains(mode: str, num_chains: int, chain_length: int, seed: int,
                cache_dir: str | Path | None = None, task_set: str = "articulated") -> list[Chain]:
    """Chains of the given `eval.sequences` mode (seed and task_set only affect "playtable")."""
    if mode == "official":
        return official_chains(num_chains, chain_length, cache_dir)
    if mode == "playtable":
        return generate_chains(num_chains, chain_length, seed, task_set)
    raise ValueError(f"sequences must be one of {SEQUENCE_MODES}, got {mode!r}")
