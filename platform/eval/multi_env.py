"""Several environments per evaluation actor: a `WorkerPool` whose slots are environments.

The rollout scheduler already makes one batched `act_fn` call per round for every environment
in flight (platform/eval/scheduler.py); with `eval.envs_per_worker = k`, each of the n Ray
actors owns k environments, so n x k environments share that one forward. A round costs one
call per actor (`call_many`: its environments' calls run one after another in the actor), and
the environments of one actor share its process and cores. Slot s is environment s % k of
actor s // k; with k = 1 this is exactly `WorkerPool`.

An actor that crashes takes its k environments with it: every slot of that actor is reported
failed, so the scheduler re-queues all their jobs (from their start) on the replaced actor.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from platform.eval.workers import ChainWorker, WorkerPool


class MultiEnvWorker:
    """k workers (one environment each) in one process; runs their calls in order."""

    def __init__(self, worker_cls: type, args: tuple, k: int) -> None:
        self.envs = [worker_cls(*args) for _ in range(k)]

    def call_many(self, calls: list[tuple[int, str, tuple]]) -> list[Any]:
        """Run `(env, method, args)` calls in order; their results in the same order."""
        return [getattr(self.envs[e], method)(*args) for e, method, args in calls]

    def ping(self) -> bool:
        """Liveness check."""
        return True


class MultiEnvPool(WorkerPool):
    """n actors of `envs_per_worker` environments each, behind WorkerPool's slot interface."""

    def __init__(self, make: Callable[[], tuple], n: int, use_ray: bool, envs_per_worker: int,
                 worker_cpus: float = 0.0, max_restarts: int = 3, worker_cls: type = ChainWorker,
                 worker_threads: int = 1, groups: int = 2) -> None:
        if envs_per_worker < 1:
            raise ValueError(f"envs_per_worker must be >= 1, got {envs_per_worker}")
        self.envs_per_worker = envs_per_worker
        super().__init__(lambda: (worker_cls, make(), envs_per_worker), n, use_ray, worker_cpus=worker_cpus,
                         max_restarts=max_restarts, worker_cls=MultiEnvWorker, worker_threads=worker_threads,
                         groups=groups)

    @property
    def n_slots(self) -> int:
        """Environments in the pool (the scheduler's workers)."""
        return len(self.workers) * self.envs_per_worker

    def submit(self, calls: list[tuple[int, str, tuple]]) -> Any:
        """Start `(slot, method, args)` calls as one `call_many` per actor (actors in parallel)."""
        k = self.envs_per_worker
        per_actor: dict[int, list[tuple[int, tuple[int, str, tuple]]]] = {}
        for slot, method, args in calls:
            per_actor.setdefault(slot // k, []).append((slot, (slot % k, method, args)))
        inner = super().submit([(a, "call_many", ([c for _, c in items],)) for a, items in per_actor.items()])
        return per_actor, inner

    def collect(self, pending: Any) -> tuple[dict[int, Any], list[int]]:
        """Results per slot, and the slots lost to a crashed (and replaced) actor."""
        per_actor, inner = pending
        results, failed_actors = super().collect(inner)
        k = self.envs_per_worker
        out = {slot: res for a, res_list in results.items()
               for (slot, _), res in zip(per_actor[a], res_list, strict=True)}
        failed = [a * k + e for a in failed_actors for e in range(k)]
        return out, failed


def make_pool(make: Callable[[], tuple], n_workers: int, envs_per_worker: int, use_ray: bool,
              worker_cpus: float = 0.0, max_restarts: int = 3, worker_cls: type = ChainWorker,
              worker_threads: int = 1, groups: int = 2) -> WorkerPool:
    """A pool of `n_workers` actors with `envs_per_worker` environments each (1: WorkerPool itself),
    stepped in `groups` turns (eval.pipeline_groups)."""
    kw = dict(worker_cpus=worker_cpus, max_restarts=max_restarts, worker_cls=worker_cls,
              worker_threads=worker_threads, groups=groups)
    if envs_per_worker == 1:
        return WorkerPool(make, n_workers, use_ray, **kw)
    return MultiEnvPool(make, n_workers, use_ray, envs_per_worker, **kw)


def pool_slots(pool: WorkerPool) -> int:
    """How many environments a pool steps at once (its slots)."""
    return getattr(pool, "n_slots", len(pool.workers))


__all__ = ["MultiEnvWorker", "MultiEnvPool", "make_pool", "pool_slots"]
