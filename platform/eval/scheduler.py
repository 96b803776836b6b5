"""The one rollout scheduler: jobs (CALVIN chains, LIBERO episodes) on a pool of workers, with
the policy's inference batched across workers between rounds.

A protocol describes its jobs through `Rollouts` (how a job starts on a worker, what the
policy is told, what happens after each executed chunk); the scheduler owns everything else:
which worker runs which job, one batched `act_fn` call per round for every environment of a
group in flight (several per actor with platform/eval/multi_env.py), one `run_chunk` round
trip per actor per round, re-queueing the job of a worker that crashed (the pool replaces the
worker), and progress lines. The actors form `eval.pipeline_groups` groups of whole actors
that take turns: while one group's environments simulate their chunks, the policy acts for
the next group in this process, so inference and simulation overlap (one group: every round
waits for both in turn).

A protocol may also name calls that end a job on its worker (`end`, e.g. fetching a recorded
chain's frames); a worker that crashes during them loses the job, which is re-queued and run
again from its start. A job's sampler noise comes from its own seeded generator, and the
policy runner acts on each row alone with a fixed thread count (`eval.inference_threads`,
`eval.batched_inference: false`), so results do not depend on which worker ran a job, on how
many workers, environments per worker or groups there are, or on what else was in the round
(`eval.batched_inference: true` runs the round as one forward: faster, equal up to float
reduction order in batched matmuls)."""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from platform.eval.multi_env import pool_slots
from platform.eval.workers import WorkerPool

# act_fn(obs: dict of stacked arrays (n, ...), instructions: list[str], noise (n, T, A)) -> (n, T, A);
# it may have `reset(rows)`, called with a (n,) bool mask of the rows starting an instruction.
ActFn = Callable[[dict, list[str], np.ndarray], np.ndarray]
Call = tuple[str, tuple]  # (worker method, arguments)


class Rollouts(Protocol):
    """What a protocol tells the scheduler about its jobs."""

    noun: str  # "chains", "episodes": for progress lines

    def begin(self, job: Any) -> tuple[Any, list[Call]]:
        """A fresh driver-side state for `job` and the worker calls that start it, in order."""

    def started(self, state: Any, result: Any) -> dict:
        """Take the last start call's result (a new job or instruction); return the obs."""

    def instruction(self, state: Any) -> str:
        """The instruction the policy is conditioned on now."""

    def chunk_steps(self, state: Any, execute_steps: int) -> int:
        """How many actions of the next chunk may run."""

    def advance(self, state: Any, obs: dict, success: bool, steps: int) -> list[Call] | None:
        """Account one executed chunk (`obs`: the frame after it). None: keep going; [] : the job is done; calls: a new
        instruction starts with them (their last result goes to `started`)."""

    def noise_rng(self, job: Any) -> np.random.Generator:
        """The job's own sampler-noise generator."""

    def prefers(self, job: Any, last_job: Any | None) -> bool:
        """Whether a worker that last ran `last_job` should take `job` first (env reuse)."""

    # optional: end(state) -> list[Call] run when the job is done (the last result goes to
    # ended(state, result)); a protocol without them ends its jobs with no call


@dataclass
class _Slot:
    job: Any
    state: Any
    rng: np.random.Generator
    obs: dict | None = None
    fresh: bool = True  # the next prediction is the first of a new instruction


@dataclass
class RolloutResult:
    """What the scheduler returns: each job's final state in job order, and the counters."""

    states: list[Any]
    env_steps: int
    wall_s: float
    policy_resets: int
    worker_restarts: int


def run_rollouts(jobs: list[Any], pool: WorkerPool, act_fn: ActFn, chunk_shape: tuple[int, int],
                 execute_steps: int, rollouts: Rollouts, progress: bool = True) -> RolloutResult:
    """Run every job to its end on the pool's workers; see the module docstring."""
    t0 = time.time()
    queue = list(jobs)
    slots: dict[int, _Slot] = {}
    done: dict[int, Any] = {}  # id(job) -> final state
    last_job: dict[int, Any] = {}  # worker -> the job it ran last (its env may be reused)
    counters = {"env_steps": 0, "policy_resets": 0}
    n_workers = pool_slots(pool)  # environments: several per actor with eval.envs_per_worker
    end = getattr(rollouts, "end", None)  # optional (see Rollouts)

    def requeue(failed: list[int]) -> None:
        for w in failed:
            last_job.pop(w, None)
            slot = slots.pop(w, None)
            if slot is not None:
                queue.insert(0, slot.job)

    def run_calls(calls: dict[int, list[Call]], ending: frozenset[int] = frozenset()) -> list[int]:
        """Run each worker's calls in order, batched across workers; the last results go to
        `started` (to `ended` for the workers in `ending`). Returns the workers that crashed
        (their jobs are re-queued)."""
        crashed: list[int] = []
        pending = {w: list(c) for w, c in calls.items()}
        while pending:
            results, failed = pool.call([(w, *c.pop(0)) for w, c in pending.items()])
            requeue(failed)
            crashed += failed
            for w, result in results.items():
                if not pending[w] and w in ending:
                    rollouts.ended(slots[w].state, result)
                elif not pending[w]:
                    slots[w].obs = rollouts.started(slots[w].state, result)
            pending = {w: c for w, c in pending.items() if c and w not in failed}
        return crashed

    def assign(idle: list[int]) -> None:
        """Give idle workers the next jobs (a worker's preferred job first) and start them."""
        calls: dict[int, list[Call]] = {}
        for w in idle:
            if not queue:
                break
            pick = next((i for i, job in enumerate(queue) if rollouts.prefers(job, last_job.get(w))), 0)
            job = queue.pop(pick)
            state, start = rollouts.begin(job)
            slots[w] = _Slot(job, state, rollouts.noise_rng(job))
            last_job[w] = job
            calls[w] = start
        crashed = run_calls(calls) if calls else []
        if crashed:
            assign(crashed)

    group_of = pool.slot_group
    inflight: deque[tuple[int, Any]] = deque()  # (group, its submitted run_chunk calls), oldest first

    def launch(g: int) -> None:
        """One batched act_fn call for group g's environments, then their chunks submitted."""
        active = sorted(w for w in slots if group_of(w) == g)
        if not active:
            return
        first = slots[active[0]].obs
        obs = {k: np.stack([slots[w].obs[k] for w in active]) for k in first}
        texts = [rollouts.instruction(slots[w].state) for w in active]
        noise = np.stack([slots[w].rng.standard_normal(chunk_shape) for w in active])
        fresh = np.array([slots[w].fresh for w in active])
        if fresh.any() and hasattr(act_fn, "reset"):
            act_fn.reset(fresh)  # CALVIN: model.reset() at every new instruction
            counters["policy_resets"] += int(fresh.sum())
        for w in active:
            slots[w].fresh = False
        chunks = act_fn(obs, texts, noise.astype(np.float32))
        inflight.append((g, pool.submit([
            (w, "run_chunk", (chunks[row][:execute_steps],
                              rollouts.chunk_steps(slots[w].state, execute_steps)))
            for row, w in enumerate(active)])))

    def settle(results: dict[int, Any]) -> None:
        """Account the executed chunks; start new instructions, end finished jobs."""
        finished, next_calls = [], {}
        for w, (o, success, steps) in results.items():
            slot = slots[w]
            counters["env_steps"] += steps
            slot.obs = o
            after = rollouts.advance(slot.state, o, bool(success), steps)
            if after is None:
                continue
            if after:
                # a new instruction: the rest of the chunk is dropped and predicted afresh
                slot.fresh = True
                next_calls[w] = after
            else:
                finished.append(w)
        end_calls = {w: c for w in finished if (c := end(slots[w].state))} if end else {}
        for w in finished:  # before run_calls: a crash there re-queues the actor's other slots
            if w not in end_calls:
                slot = slots.pop(w)
                done[id(slot.job)] = slot.state
        if next_calls or end_calls:
            run_calls({**next_calls, **end_calls}, frozenset(end_calls))
        for w in end_calls:
            if w in slots:  # its end calls ran (a crash re-queued the job instead)
                slot = slots.pop(w)
                done[id(slot.job)] = slot.state

    # Groups take turns: while one group's environments execute their chunks in the actors, the
    # policy acts for the next group in this process, so the driver's forward and the actors'
    # simulation overlap (with one group, every round waits for both in turn).
    assign(list(range(n_workers)))
    for g in sorted({group_of(w) for w in slots}):
        launch(g)
    last_print = time.time()
    while inflight:
        g, pending = inflight.popleft()
        results, failed = pool.collect(pending)
        requeue(failed)
        settle(results)
        busy = {h for h, _ in inflight}  # an actor in flight takes no new calls
        idle = [w for w in range(n_workers) if w not in slots and group_of(w) not in busy]
        if idle and queue:
            assign(idle)
        for h in sorted({group_of(w) for w in slots} - busy):
            launch(h)
        if progress and time.time() - last_print > 15:
            last_print = time.time()
            print(f"[eval] {len(done)}/{len(jobs)} {rollouts.noun} done, {counters['env_steps']} env "
                  f"steps, {time.time() - t0:.0f}s", flush=True)
    return RolloutResult([done[id(job)] for job in jobs], counters["env_steps"], time.time() - t0,
                         counters["policy_resets"], pool.restarts)
