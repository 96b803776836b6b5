"""The LIBERO evaluation protocol, run over a pool of simulation workers (Ray actors or in-process).

Per task of the suite: `rollouts_per_task` episodes (paper: 20), episode r starting from the
benchmark's fixed initial state r (mod 50, LIBERO's own evaluation), conditioned on the task's
language instruction, for at most the suite's step limit (platform.envs.libero.MAX_STEPS).
An episode succeeds at the first step LIBERO's `check_success` holds. Chunks are executed
as for CALVIN: predict T actions, run the first `execute_steps` open-loop, predict again.
Metrics: success rate per task and per suite (the mean over tasks).

Determinism: each episode's sampler noise comes from its own generator seeded with
(seed, task, rollout), and the simulator is deterministic from a fixed initial state, so the
results do not depend on the number of workers or on which worker ran an episode (up to float
reduction order in batched matmuls).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from platform.config.libero import LiberoEnvConfig, LiberoEvalConfig
from platform.eval.multi_env import make_pool
from platform.eval.scheduler import ActFn, Call, run_rollouts
from platform.eval.workers import WorkerPool


@dataclass(frozen=True)
class Episode:
    """One rollout: a task, the index of its fixed initial state, and the rollout number."""

    index: int
    task_id: int
    init_index: int
    rollout: int


class LiberoWorker:
    """Owns one LIBERO env at a time (rebuilt when the task changes) and executes chunks."""

    def __init__(self, suite: str, env_cfg: LiberoEnvConfig) -> None:
        self.suite = suite
        self.env_cfg = env_cfg
        self.env = None
        self.task_id: int | None = None

    def start_episode(self, task_id: int, init_index: int, seed: int) -> tuple[dict, str]:
        """Reset to the task's fixed initial state; return the observation and instruction."""
        from platform.envs.libero import LiberoEnv

        if self.task_id != task_id:
            if self.env is not None:
                self.env.close()
            self.env = LiberoEnv(self.suite, task_id, self.env_cfg)
            self.task_id = task_id
        obs = self.env.reset(seed=seed, state={"init_index": init_index})
        return obs, self.env.language

    def run_chunk(self, actions: np.ndarray, max_steps: int) -> tuple[dict, bool, int]:
        """Execute up to `max_steps` actions of the chunk; stop at the first success."""
        success, steps = False, 0
        obs = self.env.observation()
        for action in np.asarray(actions, dtype=np.float64)[:max_steps]:
            action = np.clip(action, -1.0, 1.0)
            action[6] = 1.0 if action[6] >= 0 else -1.0  # binary gripper, as for CALVIN
            obs, info = self.env.step(action)
            steps += 1
            if info["success"]:
                success = True
                break
        return obs, success, steps

    def ping(self) -> bool:
        """Liveness check."""
        return True


def make_episodes(task_ids: list[int], rollouts: int, num_init_states: int = 50) -> list[Episode]:
    """Episodes ordered by task (so a worker keeps its env), rollout r on init state r mod n."""
    eps = []
    for t in task_ids:
        for r in range(rollouts):
            eps.append(Episode(len(eps), t, r % num_init_states, r))
    return eps


@dataclass
class EpisodeState:
    """Driver-side progress of one episode."""

    episode: Episode
    max_steps: int
    instruction: str = ""
    steps: int = 0
    success: bool = False
    final_robot_obs: list[float] = field(default_factory=list)


@dataclass
class EpisodeRollouts:
    """The LIBERO episode protocol as the rollout scheduler drives it."""

    max_steps: int
    seed: int
    noun: str = "episodes"

    def begin(self, ep: Episode) -> tuple[EpisodeState, list[Call]]:
        """Reset the worker's env (rebuilt if the task changes) to the fixed initial state."""
        return (EpisodeState(ep, self.max_steps),
                [("start_episode", (ep.task_id, ep.init_index, self.seed * 100_003 + ep.index))])

    def started(self, state: EpisodeState, result: tuple[dict, str]) -> dict:
        """start_episode returns the observation and the task's instruction."""
        obs, state.instruction = result
        return obs

    def instruction(self, state: EpisodeState) -> str:
        """The task's language instruction."""
        return state.instruction

    def chunk_steps(self, state: EpisodeState, execute_steps: int) -> int:
        """The chunk runs until the suite's step limit."""
        return min(state.max_steps - state.steps, execute_steps)

    def advance(self, state: EpisodeState, obs: dict, success: bool, steps: int) -> list[Call] | None:
        """An episode ends at its first success or at the step limit."""
        state.steps += steps
        state.success = success
        state.final_robot_obs = [float(x) for x in obs["robot_obs"]]
        return [] if success or state.steps >= state.max_steps else None

    def noise_rng(self, ep: Episode) -> np.random.Generator:
        """Noise seeded by (seed, task, rollout): independent of the worker that runs it."""
        return np.random.default_rng([self.seed, ep.task_id, ep.rollout, 23])

    def prefers(self, ep: Episode, last: Episode | None) -> bool:
        """A worker keeps its env: it takes an episode of the task it last ran first."""
        return last is not None and ep.task_id == last.task_id


def run_episodes(episodes: list[Episode], pool: WorkerPool, act_fn: ActFn,
                 chunk_shape: tuple[int, int], max_steps: int, execute_steps: int, seed: int,
                 task_names: dict[int, str] | None = None, progress: bool = True) -> dict:
    """Run every episode on the pool with batched inference; return metrics and details."""
    res = run_rollouts(episodes, pool, act_fn, chunk_shape, execute_steps,
                       EpisodeRollouts(max_steps, seed), progress)
    names = task_names or {}
    details = [{"task_id": st.episode.task_id, "task": names.get(st.episode.task_id, f"task_{st.episode.task_id:02d}"),
                "init_index": st.episode.init_index,
                "rollout": st.episode.rollout, "success": st.success, "steps": st.steps,
                "instruction": st.instruction, "final_robot_obs": st.final_robot_obs}
               for st in res.states]
    return summarize(details, res.env_steps, res.wall_s, res.worker_restarts, task_names)


def summarize(details: list[dict], env_steps: int, wall_s: float, restarts: int,
              task_names: dict[int, str] | None = None) -> dict:
    """Success rate per task and per suite (mean over tasks) from finished episodes."""
    per_task: dict[int, list[bool]] = {}
    for d in details:
        per_task.setdefault(d["task_id"], []).append(d["success"])
    metrics: dict = {}
    rates = []
    for t in sorted(per_task):
        name = (task_names or {}).get(t) or f"task_{t:02d}"
        rate = float(np.mean(per_task[t]))
        rates.append(rate)
        metrics[f"eval/task/{name}"] = rate
        metrics[f"eval/task_n/{name}"] = len(per_task[t])
    metrics["eval/success_rate"] = float(np.mean(rates)) if rates else 0.0
    metrics["eval/num_episodes"] = len(details)
    metrics["eval/env_steps"] = env_steps
    metrics["eval/wall_s"] = wall_s
    metrics["eval/rollouts_per_hour"] = len(details) / max(wall_s, 1e-9) * 3600.0
    metrics["eval/worker_restarts"] = restarts
    return {"metrics": metrics, "episodes": details}


def run_libero(act_fn: ActFn, chunk_shape: tuple[int, int], suite: str, cfg: LiberoEvalConfig,
               execute_steps: int, num_workers: int, seed: int, use_ray: bool,
               worker_cpus: float = 0.0, max_restarts: int = 3, progress: bool = True,
               worker_threads: int = 1, envs_per_worker: int = 1, pipeline_groups: int = 2) -> dict:
    """The whole protocol for one suite: build the pool, run, close; plain dict of results."""
    from platform.envs.libero import MAX_STEPS, canonical_suite, task_names

    suite = canonical_suite(suite)
    names = task_names(suite, cfg.env.renderer)
    ids = list(cfg.task_ids) or list(range(len(names)))
    bad = [t for t in ids if t >= len(names)]
    if bad:
        raise ValueError(f"eval.libero.task_ids {bad} out of range for {suite} ({len(names)} tasks)")
    episodes = make_episodes(ids, cfg.rollouts_per_task)
    max_steps = cfg.max_steps or MAX_STEPS[suite]
    k = max(1, min(envs_per_worker, -(-len(episodes) // max(1, num_workers))))
    n = max(1, min(num_workers, -(-len(episodes) // k)))
    if use_ray:
        from platform.cluster import init_ray

        init_ray()
    pool = make_pool(lambda: (suite, cfg.env), n, k, use_ray=use_ray, worker_cpus=worker_cpus,
                     max_restarts=max_restarts, worker_cls=LiberoWorker,
                     worker_threads=worker_threads, groups=pipeline_groups)
    try:
        if progress:
            print(f"[eval] {suite}: {len(ids)} tasks x {cfg.rollouts_per_task} rollouts, "
                  f"<= {max_steps} steps, {n} workers", flush=True)
        result = run_episodes(episodes, pool, act_fn, chunk_shape, max_steps, execute_steps, seed,
                              {t: names[t] for t in ids}, progress)
    finally:
        pool.close()
    result["suite"] = suite
    return result
