"""Several environments per evaluation actor (platform/eval/multi_env.py): the policy steps all
environments in flight with one batched forward per round, and the chain results for a seed are
those of one environment per actor and of one forward per environment."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from models.mdt.policy import MDTPolicy
from platform.config.playtable import PlayTableConfig
from platform.eval.chains import generate_chains
from platform.eval.multi_env import MultiEnvPool, make_pool, pool_slots
from platform.eval.protocol import run_chains
from platform.eval.workers import WorkerPool
from platform.evaluate import PolicyRunner
from tests.test_eval_protocol import ExpertWorker, zero_policy
from tests.test_models_mdt import tiny_config

pytestmark = pytest.mark.usefixtures("torch_one_thread")

ENV = PlayTableConfig(image_size_static=32, image_size_gripper=32)
CHUNK = (10, 7)


class Recorder:
    """An act_fn wrapper that keeps every call's batch size and actions."""

    def __init__(self, act) -> None:
        self.act, self.sizes, self.actions = act, [], []

    def reset(self, rows: np.ndarray) -> None:
        if hasattr(self.act, "reset"):
            self.act.reset(rows)

    def __call__(self, obs, texts, noise):
        out = self.act(obs, texts, noise)
        self.sizes.append(len(texts))
        self.actions.append(np.array(out))
        return out


class OneForwardPerEnv:
    """The unbatched path: the policy runs once per environment (B = 1), as the authors' loop."""

    def __init__(self, runner: PolicyRunner) -> None:
        self.runner = runner

    def reset(self, rows: np.ndarray) -> None:
        self.runner.reset(rows)

    def __call__(self, obs, texts, noise):
        return np.concatenate([self.runner({k: v[i : i + 1] for k, v in obs.items()}, texts[i : i + 1],
                                           noise[i : i + 1]) for i in range(len(texts))])


def _run(pool: WorkerPool, act, chains, max_steps: int = 150) -> dict:
    try:
        return run_chains(chains, pool, act, CHUNK, lambda t: t, max_steps, 10, seed=0, progress=False)
    finally:
        pool.close()


def _fixed_mdt() -> MDTPolicy:
    torch.manual_seed(0)
    return MDTPolicy(tiny_config()).eval()


def test_pool_slots_are_environments_and_make_pool_keeps_one_env_per_actor_as_today():
    one = make_pool(lambda: (ENV,), 2, 1, use_ray=False)
    assert type(one) is WorkerPool and pool_slots(one) == 2
    multi = make_pool(lambda: (ENV,), 2, 3, use_ray=False)
    assert isinstance(multi, MultiEnvPool) and pool_slots(multi) == 6 and len(multi.workers) == 2
    with pytest.raises(ValueError, match="envs_per_worker"):
        MultiEnvPool(lambda: (ENV,), 1, False, 0)


@pytest.mark.slow
def test_several_envs_per_actor_give_the_chain_results_of_one_env_per_actor():
    chains = generate_chains(4, 5, seed=1)
    single = _run(WorkerPool(lambda: (ENV,), 4, use_ray=False, worker_cls=ExpertWorker), zero_policy, chains)
    multi = _run(MultiEnvPool(lambda: (ENV,), 2, False, 2, worker_cls=ExpertWorker), zero_policy, chains)
    assert multi["chains"] == single["chains"]
    assert multi["metrics"]["eval/avg_len"] == single["metrics"]["eval/avg_len"] > 0


def test_a_policy_step_for_n_environments_is_one_batched_forward():
    chains = generate_chains(6, 5, seed=0)
    runner = PolicyRunner(_fixed_mdt())
    rec = Recorder(runner)
    out = _run(MultiEnvPool(lambda: (ENV,), 2, False, 3, groups=1), rec, chains, max_steps=30)
    # 6 chains on 6 environments, every first instruction fails after 30 steps = 3 chunks:
    # 3 rounds, each ONE forward over all 6 environments
    assert rec.sizes == [6, 6, 6]
    assert out["metrics"]["eval/env_steps"] == 6 * 30
    # two groups (the default) take turns: one forward per actor's 3 environments, 6 in all,
    # and the same chains and actions as one group
    turns = Recorder(runner)
    piped = _run(MultiEnvPool(lambda: (ENV,), 2, False, 3), turns, chains, max_steps=30)
    assert turns.sizes == [3] * 6 and piped["chains"] == out["chains"]
    np.testing.assert_array_equal(np.concatenate(turns.actions[0:2]), rec.actions[0])


def test_batched_inference_gives_the_chain_results_of_one_forward_per_environment():
    chains = generate_chains(4, 5, seed=3)
    policy = _fixed_mdt()
    batched = Recorder(PolicyRunner(policy))
    unbatched = Recorder(OneForwardPerEnv(PolicyRunner(policy)))
    a = _run(MultiEnvPool(lambda: (ENV,), 1, False, 4), batched, chains, max_steps=40)
    b = _run(WorkerPool(lambda: (ENV,), 4, use_ray=False, groups=1), unbatched, chains, max_steps=40)
    assert a["chains"] == b["chains"]  # per chain: successes and each task's outcome and steps
    assert batched.sizes == unbatched.sizes and max(batched.sizes) == 4
    for x, y in zip(batched.actions, unbatched.actions, strict=True):
        np.testing.assert_allclose(x, y, rtol=0, atol=1e-5)  # the same actions, up to rounding


@pytest.mark.slow
def test_ray_actors_with_several_envs_match_in_process_and_survive_a_crash(ray_local):
    chains = generate_chains(4, 2, seed=2)  # 2 instructions a chain: the crash lands mid-chain

    def run(kill_at: int | None = None) -> dict:
        pool = MultiEnvPool(lambda: (ENV,), 2, True, 2, worker_cls=ExpertWorker, max_restarts=2)
        calls = {"n": 0}

        def act(obs, texts, noise):
            calls["n"] += 1
            if calls["n"] == kill_at:
                pool.kill_for_test(0)  # actor 0: environments 0 and 1
            return zero_policy(obs, texts, noise)

        return _run(pool, act, chains)

    local = _run(MultiEnvPool(lambda: (ENV,), 2, False, 2, worker_cls=ExpertWorker), zero_policy, chains)
    clean, crashed = run(), run(kill_at=6)
    assert clean["chains"] == local["chains"]
    assert crashed["metrics"]["eval/worker_restarts"] == 1
    assert [c["successes"] for c in crashed["chains"]] == [c["successes"] for c in clean["chains"]]
