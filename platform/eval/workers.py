"""Simulation workers: one environment each, stepped in chunks; Ray actors or in-process.

A worker runs a whole predicted action chunk per call and checks the task oracle after every
step, so the driver makes one round trip per chunk per environment and batches the policy's
inference across all workers between rounds.

Workers are env-agnostic: they get an `EnvFactory`, a picklable callable that builds
`(EnvAdapter, oracle)` inside the worker process (the play table here, the official calvin_env
in platform/envs/calvin_env.py). The env must accept `reset(seed=, state={"symbolic": ...})`;
the oracle is anything with CALVIN's `get_task_info_for_set(start_info, end_info, tasks)`.

Recording (`start_chain(..., record=True)`): every executed step is rendered and its static
camera frame (`rgb_static`, at the policy's image size) kept until `take_frames()`; a chain
started without it renders only each chunk's last frame and keeps nothing, as before.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

OBS_KEYS = ("rgb_static", "rgb_gripper", "robot_obs")


class TaskOracle(Protocol):
    """CALVIN's Tasks interface, as the protocol uses it."""

    def get_task_info_for_set(self, start_info: dict, end_info: dict, tasks: set[str]) -> set[str]:
        """The tasks of `tasks` that were solved between the two info snapshots."""


EnvFactory = Callable[[], tuple[Any, TaskOracle]]


@dataclass(frozen=True)
class PlayTableFactory:
    """Builds the built-in play table and its oracle (picklable, for Ray actors)."""

    cfg: Any  # PlayTableConfig

    def __call__(self) -> tuple[Any, TaskOracle]:
        """A fresh PlayTableEnv and TaskOracle."""
        from platform.envs.playtable.env import PlayTableEnv
        from platform.envs.playtable.tasks import TaskOracle as PlayTableOracle

        return PlayTableEnv(self.cfg), PlayTableOracle()


class ChainWorker:
    """Owns one env and its oracle; executes chunks for the chain protocol."""

    def __init__(self, env_factory: EnvFactory | Any) -> None:
        """`env_factory` builds (env, oracle); a PlayTableConfig means the play table."""
        if not callable(env_factory):
            env_factory = PlayTableFactory(env_factory)
        self.env, self.oracle = env_factory()
        self.start_info: dict | None = None
        self.task: str | None = None
        self.obs: dict | None = None
        self.recording = False
        self.frames: list[np.ndarray] = []

    def start_chain(self, symbolic: dict, seed: int, record: bool = False) -> None:
        """Reset the scene to a symbolic state (block placement drawn from `seed`); `record`:
        keep every executed step's static frame until `take_frames`."""
        self.recording = bool(record)
        self.frames = []  # a chain restarted on this worker starts its recording afresh
        self.obs = self.env.reset(seed=seed, state={"symbolic": symbolic})

    def start_task(self, task: str) -> dict:
        """Begin a subtask: remember the scene as the oracle's start; return the observation."""
        self.task = task
        self.start_info = self.env.get_info()
        return _policy_obs(self.obs)

    def run_chunk(self, actions: np.ndarray, max_steps: int) -> tuple[dict, bool, int]:
        """Execute up to `max_steps` actions of the chunk; stop at the first oracle success."""
        success, steps = False, 0
        acts = np.asarray(actions, dtype=np.float64)[:max_steps]
        for i, action in enumerate(acts):
            action = action.copy()
            action[:6] = np.clip(action[:6], -1.0, 1.0)
            action[6] = 1.0 if action[6] >= 0 else -1.0  # the envs take a binary gripper
            # only the chunk's last frame reaches the policy: rendering the others is wasted
            # (rendering does not touch the physics; ~8x faster on calvin_env's CPU renderer)
            self.obs, info = self.env.step(action, render=self.recording or i == len(acts) - 1)
            steps += 1
            if self.recording:
                # copied: an env may render into a buffer it reuses at the next step
                self.frames.append(np.array(self.obs["rgb_static"], dtype=np.uint8))
            if self.oracle.get_task_info_for_set(self.start_info, info, {self.task}):
                success = True
                break
        if success and steps < len(acts) and not self.recording:  # recording rendered it already
            self.obs = self.env.get_obs()  # the frame the next instruction starts from
        return _policy_obs(self.obs), success, steps

    def take_frames(self) -> np.ndarray:
        """The recorded frames (n, H, W, 3) uint8, one per executed step; stops recording."""
        frames = np.stack(self.frames) if self.frames else np.zeros((0, 0, 0, 3), np.uint8)
        self.frames, self.recording = [], False
        return frames

    def ping(self) -> bool:
        """Liveness check."""
        return True

    def torch_threads(self) -> int:
        """The intra-op thread count torch has (or would have, once imported) in this worker."""
        import torch

        return torch.get_num_threads()


def _policy_obs(obs: dict) -> dict:
    """The observation keys the policy sees."""
    return {k: obs[k] for k in OBS_KEYS}


class WorkerPool:
    """N workers behind one interface: Ray actors (`use_ray`) or plain objects in-process.

    A Ray actor that dies is replaced (up to `max_restarts` times in all); the caller is told
    which worker restarted so it can rerun that worker's chain from the start.
    """

    envs_per_worker = 1  # environments per actor (platform/eval/multi_env.py has several)

    def __init__(self, make: Callable[[], Any], n: int, use_ray: bool, worker_cpus: float = 0.0,
                 max_restarts: int = 3, worker_cls: type = ChainWorker, worker_threads: int = 1,
                 groups: int = 2) -> None:
        """`worker_threads`: the torch/OpenMP threads of each actor, whatever Ray reserves
        (Ray sets OMP_NUM_THREADS from `worker_cpus`, so results would depend on it).
        `groups`: how many sets of whole actors the scheduler steps in turn (`slot_group`)."""
        if groups < 1:
            raise ValueError(f"groups must be >= 1, got {groups}")
        self.use_ray = use_ray
        self.groups = groups
        self.worker_cls = worker_cls
        self.restarts_left = max_restarts
        self.restarts = 0
        if use_ray:
            import ray

            threads = str(int(worker_threads))  # merged into the job's env_vars by Ray
            env = {"env_vars": {"OMP_NUM_THREADS": threads, "MKL_NUM_THREADS": threads}}
            self._actor_cls = ray.remote(num_cpus=worker_cpus, max_restarts=0,
                                         runtime_env=env)(worker_cls)
        self._make = make
        self.workers = [self._new() for _ in range(n)]

    def slot_group(self, slot: int) -> int:
        """The group of a slot: its actor's index modulo the groups (never more than actors),
        so the environments of one actor are always in the same group."""
        return (slot // self.envs_per_worker) % min(self.groups, len(self.workers))

    def _new(self):
        return self._actor_cls.remote(*self._make()) if self.use_ray else self.worker_cls(*self._make())

    def call(self, calls: list[tuple[int, str, tuple]]) -> tuple[dict[int, Any], list[int]]:
        """Run `(worker, method, args)` calls in parallel; return results and restarted workers."""
        return self.collect(self.submit(calls))

    def submit(self, calls: list[tuple[int, str, tuple]]) -> Any:
        """Start the calls (Ray: in the actors, now; in-process: deferred to `collect`); at most
        one call per worker."""
        if not self.use_ray:
            return list(calls)
        return {w: getattr(self.workers[w], m).remote(*a) for w, m, a in calls}

    def collect(self, pending: Any) -> tuple[dict[int, Any], list[int]]:
        """Wait for submitted calls; their results and the workers that crashed (replaced)."""
        if not self.use_ray:
            return {w: getattr(self.workers[w], m)(*a) for w, m, a in pending}, []
        import ray

        results, failed = {}, []
        for w, fut in pending.items():
            try:
                results[w] = ray.get(fut)
            except (ray.exceptions.RayActorError, ray.exceptions.WorkerCrashedError):
                failed.append(w)
        for w in failed:
            if self.restarts_left <= 0:
                raise RuntimeError(f"eval worker {w} crashed and no restarts are left")
            self.restarts_left -= 1
            self.restarts += 1
            print(f"[eval] worker {w} crashed; replacing it and rerunning its chain", flush=True)
            self.workers[w] = self._new()
        return results, failed

    def kill_for_test(self, w: int) -> None:
        """Kill worker `w`'s process (used to test recovery)."""
        import ray

        ray.kill(self.workers[w], no_restart=True)

    def close(self) -> None:
        """Stop all actors."""
        if self.use_ray:
            import ray

            for w in self.workers:
                ray.kill(w, no_restart=True)
