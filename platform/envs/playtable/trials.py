"""Single-task expert trials from random applicable states (for the expert benchmark and tests).

A start state is drawn among CALVIN's 192 initial states and the states one task away from
them that a task needs: a block in the open drawer (lift_*_drawer), a stack (unstack_block), or
a block in the hand (place_*, stack_block; realised by running the expert's lift first).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from platform.calvin import rules as R
from platform.envs.playtable import tasks as T
from platform.envs.playtable.env import PlayTableEnv
from platform.envs.playtable.expert import ScriptedExpert


@dataclass(frozen=True)
class StartState:
    """A realisable symbolic state plus, optionally, a block the expert lifts first."""

    symbolic: dict
    lift_first: str | None = None


def start_states(task: str) -> list[StartState]:
    """Every start state (from CALVIN's 192 and their one-step variants) where task applies."""
    out = []
    for s in R.initial_states():
        table = [b for b in T.BLOCK_NAMES if s[b] == "table"]
        if R.is_applicable(s, task):
            out.append(StartState(s))
        if task.startswith("lift_") and task.endswith("_drawer") and s["drawer"] == "open":
            for b in table:
                v = {**s, b: "drawer"}
                if R.is_applicable(v, task):
                    out.append(StartState(v))
        if task == "unstack_block" and len(table) == 2:
            for top, bottom in (table, table[::-1]):
                out.append(StartState({**s, top: "stacked_top", bottom: "stacked_bottom"}))
        if task in ("place_in_slider", "place_in_drawer", "stack_block"):
            for b in table:
                lifted = R.apply_task(s, f"lift_{b}_table")
                if R.is_applicable(lifted, task) and len(R.matching_rules(lifted, task)) == 1:
                    out.append(StartState(s, b))
    return out


def run_task(env: PlayTableEnv, expert: ScriptedExpert, task: str, rng: np.random.Generator,
             max_steps: int | None = None) -> tuple[bool, int]:
    """Run the expert on task from the current state; (oracle success, steps taken)."""
    start = env.get_info()
    expert.reset(task, rng)
    steps, ok = 0, False
    while not expert.done and (max_steps is None or steps < max_steps):
        _, info = env.step(expert.act(), render=False)
        steps += 1
        ok = ok or T.TASK_SPECS[task].check(start, info)
    return ok, steps


def trial(env: PlayTableEnv, expert: ScriptedExpert, task: str, rng: np.random.Generator) -> dict:
    """One trial from a random start state: {"ok", "steps", "prefix_ok", "start"}.

    Success is CALVIN's: the oracle holds at some step between start_info and the current info.
    """
    states = start_states(task)
    if not states:
        raise ValueError(f"no start state for task {task!r}")
    st = states[int(rng.integers(len(states)))]
    env.reset(seed=int(rng.integers(2**31)), state={"symbolic": st.symbolic}, render=False)
    if st.lift_first is not None:
        lifted, _ = run_task(env, expert, f"lift_{st.lift_first}_table", rng)
        if not lifted:
            return {"ok": False, "steps": 0, "prefix_ok": False, "start": st}
    ok, steps = run_task(env, expert, task, rng)
    return {"ok": ok, "steps": steps, "prefix_ok": True, "start": st}


def run_official_chain(env: PlayTableEnv, expert: ScriptedExpert, index: int, seed: int = 0,
                       max_steps: int = 360, sequence: tuple | None = None) -> tuple[int, str | None, int]:
    """The expert through CALVIN's official sequence `index` (platform/calvin/sequences.py), stopping at
    the first failure as the protocol does: (tasks done, failed task or None, env steps).
    The chain's randomness comes from (seed, index) alone. `sequence`: entry `index` of
    get_sequences(1000), for a caller running many chains (else only its own state's are made)."""
    from platform.calvin.sequences import get_sequence

    state, tasks = sequence if sequence is not None else get_sequence(index)
    rng = np.random.default_rng([seed, index])
    env.reset(seed=int(rng.integers(2**31)), state={"symbolic": dict(state)}, render=False)
    done, steps = 0, 0
    for task in tasks:
        ok, n = run_task(env, expert, task, rng, max_steps=max_steps)
        steps += n
        if not ok:
            return done, task, steps
        done += 1
    return done, None, steps
