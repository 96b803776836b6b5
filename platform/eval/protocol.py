"""The CALVIN chain protocol, run over a pool of simulation workers (play table or calvin_env).

Per chain (CALVIN `evaluate_policy.py`, docs/calvin.md, "Evaluation protocol"): reset once to the chain's initial
state; for each instruction reset the policy, take the oracle's start state, predict chunks and
execute them for at most `max_steps_per_task` steps (CALVIN: EP_LEN = 360); success is the
first step the oracle reports the task; the chain stops at the first failure. Metrics: success
rate at positions 1..L (the fraction of chains with at least i successes), the average length
(their sum) and the success rate of each task over its attempts.

The env is whatever the pool's workers build (platform/eval/workers.py: EnvFactory); nothing
here depends on it. `act_fn` may have a `reset(rows)` method: it is called before the first
prediction of every new instruction with a (n,) bool mask of the rows that start one, which is
how CALVIN's per-instruction `model.reset()` reaches a policy batched across environments.

Each chain's sampler noise comes from its own seeded generator and the policy acts on each
chain's row alone (platform/eval/scheduler.py), so results do not depend on which worker ran
a chain or how many workers there were; each chain's details end with the robot state it
stopped in (`final_robot_obs`), which is where two runs that diverged would show it first.

Recording (`record_chains` = n): the chains with index < n (of the chain list, whichever
worker runs them) are recorded by their worker (platform/eval/workers.py) and come back as
`videos`: per chain its frames (one per executed step) and, per attempted instruction, its
sentence, outcome and step count. Recording renders every step of those chains only and
does not change what happens in them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from platform.eval.chains import Chain
from platform.eval.scheduler import ActFn, Call, run_rollouts
from platform.eval.workers import WorkerPool


@dataclass
class ChainState:
    """Driver-side progress of one chain."""

    chain: Chain
    max_steps_per_task: int
    position: int = 0
    steps_in_task: int = 0
    successes: int = 0
    task_log: list = field(default_factory=list)
    final_robot_obs: list | None = None
    record: bool = False
    frames: np.ndarray | None = None  # the recorded frames, once the chain has ended

    @property
    def task(self) -> str:
        """The task being attempted."""
        return self.chain.tasks[self.position]


@dataclass
class ChainRollouts:
    """The CALVIN chain protocol as the rollout scheduler drives it."""

    instruction_for: Callable[[str], str]
    max_steps_per_task: int
    seed: int
    record_chains: int = 0
    noun: str = "chains"

    def begin(self, chain: Chain) -> tuple[ChainState, list[Call]]:
        """Reset the scene to the chain's initial state (recording it if its index is below
        `record_chains`), then start its first task."""
        record = chain.index < self.record_chains
        # unrecorded chains make exactly the calls they always made (custom workers keep working)
        args = (chain.initial_state, chain.seed, True) if record else (chain.initial_state, chain.seed)
        return (ChainState(chain, self.max_steps_per_task, record=record),
                [("start_chain", args), ("start_task", (chain.tasks[0],))])

    def end(self, state: ChainState) -> list[Call]:
        """A recorded chain's worker hands over its frames; others end with no call."""
        return [("take_frames", ())] if state.record else []

    def ended(self, state: ChainState, frames: np.ndarray) -> None:
        """Keep the recorded frames with the chain's state."""
        state.frames = frames

    def started(self, state: ChainState, obs: dict) -> dict:
        """start_task returns the observation the instruction starts from."""
        return obs

    def instruction(self, state: ChainState) -> str:
        """The sentence of the current task."""
        return self.instruction_for(state.task)

    def chunk_steps(self, state: ChainState, execute_steps: int) -> int:
        """The chunk runs until the task's step budget is spent."""
        return min(state.max_steps_per_task - state.steps_in_task, execute_steps)

    def advance(self, state: ChainState, obs: dict, success: bool, steps: int) -> list[Call] | None:
        """Success moves to the next task (or ends the chain); a spent budget ends the chain."""
        state.steps_in_task += steps
        state.final_robot_obs = np.asarray(obs["robot_obs"], dtype=float).tolist()
        if success:
            state.task_log.append((state.task, True, state.steps_in_task))
            state.successes += 1
            state.position += 1
            state.steps_in_task = 0
            if state.position == len(state.chain.tasks):
                return []
            # CALVIN calls model.reset() here, which restarts the authors' chunk counter
            return [("start_task", (state.task,))]
        if state.steps_in_task >= state.max_steps_per_task:
            state.task_log.append((state.task, False, state.steps_in_task))
            return []
        return None

    def noise_rng(self, chain: Chain) -> np.random.Generator:
        """Noise seeded by (seed, chain index): independent of the worker that runs it."""
        return np.random.default_rng([self.seed, chain.index, 17])

    def prefers(self, chain: Chain, last: Chain | None) -> bool:
        """Chains need no particular worker."""
        return False


def run_chains(
    chains: list[Chain],
    pool: WorkerPool,
    act_fn: ActFn,
    chunk_shape: tuple[int, int],
    instruction_for: Callable[[str], str],
    max_steps_per_task: int,
    execute_steps: int,
    seed: int,
    progress: bool = True,
    record_chains: int = 0,
) -> dict:
    """Run every chain on the pool; return metrics (plain numbers), per-chain details and the
    recorded chains' `videos` (see the module docstring)."""
    rollouts = ChainRollouts(instruction_for, max_steps_per_task, seed, record_chains)
    res = run_rollouts(chains, pool, act_fn, chunk_shape, execute_steps, rollouts, progress)
    out = summarize(res.states, res.env_steps, res.wall_s, res.worker_restarts)
    out["metrics"]["eval/policy_resets"] = res.policy_resets
    out["videos"] = [chain_video(s, instruction_for) for s in res.states if s.frames is not None]
    return out


def chain_video(state: ChainState, instruction_for: Callable[[str], str]) -> dict:
    """A recorded chain as plain data: its index, frames and per-instruction segments
    (sentence, success, steps; their steps sum to the frame count)."""
    segments = [(instruction_for(task), bool(ok), int(steps)) for task, ok, steps in state.task_log]
    return {"chain": state.chain.index, "frames": state.frames, "segments": segments}


def summarize(slots: list[ChainState], env_steps: int, wall_s: float, restarts: int) -> dict:
    """CALVIN metrics from finished chains."""
    n = len(slots)
    length = max((len(s.chain.tasks) for s in slots), default=0)
    lengths = np.array([s.successes for s in slots], dtype=float)
    metrics: dict = {"eval/num_chains": n, "eval/avg_len": float(lengths.mean()) if n else 0.0}
    for i in range(1, length + 1):
        metrics[f"eval/sr_{i}"] = float((lengths >= i).mean()) if n else 0.0
    attempts: dict[str, list[bool]] = {}
    for s in slots:
        for task, ok, _ in s.task_log:
            attempts.setdefault(task, []).append(ok)
    for task in sorted(attempts):
        metrics[f"eval/task/{task}"] = float(np.mean(attempts[task]))
        metrics[f"eval/task_n/{task}"] = len(attempts[task])
    metrics["eval/env_steps"] = env_steps
    metrics["eval/wall_s"] = wall_s
    metrics["eval/worker_restarts"] = restarts
    details = [
        {"chain": s.chain.index, "initial_state": s.chain.initial_state, "tasks": list(s.chain.tasks),
         "successes": s.successes, "log": s.task_log, "final_robot_obs": s.final_robot_obs}
        for s in slots
    ]
    return {"metrics": metrics, "chains": details}
