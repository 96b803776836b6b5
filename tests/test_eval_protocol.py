"""The CALVIN-style chain protocol on the play table, on in-process and Ray workers."""

import numpy as np
import pytest

from platform.calvin import rules as R
from platform.config.playtable import PlayTableConfig
from platform.envs.playtable import tasks as T
from platform.envs.playtable.expert import ScriptedExpert
from platform.eval.chains import generate_chains
from platform.eval.protocol import run_chains
from platform.eval.workers import ChainWorker, WorkerPool

ENV = PlayTableConfig(image_size_static=32, image_size_gripper=32)
CHUNK = (10, 7)


class ExpertWorker(ChainWorker):
    """Ignores the policy's actions and lets the scripted expert act: a policy that knows how."""

    def start_task(self, task):
        self.expert = ScriptedExpert(self.env)
        self.expert.reset(task, np.random.default_rng(0))
        return super().start_task(task)

    def run_chunk(self, actions, max_steps):
        planned = []
        for _ in range(len(actions)):
            planned.append(self.expert.act(None) if not self.expert.done else np.r_[np.zeros(6), 1.0])
            break  # re-plan from the true state at every step
        return super().run_chunk(np.array(planned), min(1, max_steps))


def zero_policy(obs, texts, noise):
    n = len(texts)
    out = np.zeros((n,) + CHUNK, dtype=np.float32)
    out[..., 6] = 1.0
    return out


def test_chains_are_deterministic_feasible_and_never_repeat_a_category():
    a = generate_chains(30, 5, seed=3)
    assert a == generate_chains(30, 5, seed=3)
    assert a != generate_chains(30, 5, seed=4)
    for chain in a:
        state = dict(chain.initial_state)
        for prev, task in zip((None,) + chain.tasks, chain.tasks, strict=False):
            assert R.is_applicable(state, task)
            assert prev is None or T.TASK_SPECS[prev].category != T.TASK_SPECS[task].category
            state = R.apply_task(state, task)


def test_a_policy_that_does_nothing_fails_every_first_instruction():
    chains = generate_chains(3, 5, seed=0)
    pool = WorkerPool(lambda: (ENV,), 2, use_ray=False)
    out = run_chains(chains, pool, zero_policy, CHUNK, lambda t: t, 30, 10, seed=0, progress=False)
    m = out["metrics"]
    assert m["eval/avg_len"] == 0.0 and m["eval/sr_1"] == 0.0
    assert m["eval/env_steps"] == 3 * 30
    assert all(c["log"] == [(c["tasks"][0], False, 30)] for c in out["chains"])


@pytest.mark.slow
def test_an_expert_policy_completes_chains_and_metrics_add_up():
    chains = generate_chains(3, 5, seed=1)
    pool = WorkerPool(lambda: (ENV,), 2, use_ray=False, worker_cls=ExpertWorker)
    out = run_chains(chains, pool, zero_policy, CHUNK, lambda t: t, 200, 10, seed=0, progress=False)
    m = out["metrics"]
    assert m["eval/sr_1"] == 1.0 and m["eval/avg_len"] >= 4.0
    assert m["eval/avg_len"] == pytest.approx(sum(m[f"eval/sr_{i}"] for i in range(1, 6)))
    assert all(v >= 0.6 for k, v in m.items() if k.startswith("eval/task/"))


@pytest.mark.slow
def test_ray_pool_gives_the_same_results_and_survives_a_crashed_worker(ray_local):
    chains = generate_chains(4, 5, seed=2)

    def run(kill_at=None):
        pool = WorkerPool(lambda: (ENV,), 2, use_ray=True, worker_cls=ExpertWorker, max_restarts=2)
        calls = {"n": 0}

        def act(obs, texts, noise):
            calls["n"] += 1
            if calls["n"] == kill_at:
                pool.kill_for_test(0)
            return zero_policy(obs, texts, noise)

        try:
            return run_chains(chains, pool, act, CHUNK, lambda t: t, 150, 10, seed=0, progress=False)
        finally:
            pool.close()

    clean, crashed = run(), run(kill_at=25)
    assert crashed["metrics"]["eval/worker_restarts"] == 1
    assert [c["successes"] for c in crashed["chains"]] == [c["successes"] for c in clean["chains"]]
    assert crashed["metrics"]["eval/avg_len"] == clean["metrics"]["eval/avg_len"]
