"""Instruction chains for the CALVIN-style protocol on the play table.

Foundation version: each chain starts from a seeded valid symbolic state and draws each next
task uniformly among those applicable in the current symbolic state whose category differs
from the previous task's (a task may not simply undo the one before it). CALVIN's exact
generator (11 categories, all 34 tasks) comes with the full task set.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from platform.envs.playtable import tasks as T


@dataclass(frozen=True)
class Chain:
    """One evaluation chain: an initial symbolic state, its tasks, and a seed for the scene."""

    index: int
    initial_state: dict
    tasks: tuple[str, ...]
    seed: int


def generate_chains(num_chains: int, chain_length: int, seed: int) -> list[Chain]:
    """`num_chains` feasible chains; the same arguments always give the same chains."""
    initial_states = T.all_initial_states()
    chains = []
    for i in range(num_chains):
        rng = np.random.default_rng([seed, i])
        state = dict(initial_states[rng.integers(len(initial_states))])
        start = dict(state)
        seq: list[str] = []
        for _ in range(chain_length):
            options = [
                t for t in T.TASKS
                if T.is_applicable(t, state)
                and (not seq or T.TASK_SPECS[t].category != T.TASK_SPECS[seq[-1]].category)
            ]
            if not options:
                raise RuntimeError(f"chain {i}: no applicable task after {seq} from {start}")
            task = options[rng.integers(len(options))]
            seq.append(task)
            state = T.apply_task(task, state)
        chains.append(Chain(i, start, tuple(seq), int(rng.integers(2**31 - 1))))
    return chains
