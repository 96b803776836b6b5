"""The env-agnostic CALVIN chain protocol: per-instruction policy resets, official sequences on
the play table, config resolution, and a full MDT evaluation through Ray actors."""

from __future__ import annotations

import numpy as np
import pytest

from platform.benchmarks import finalize
from platform.config import ConfigError, load_config
from platform.config.playtable import PlayTableConfig
from platform.eval.chains import Chain
from platform.eval.protocol import run_chains
from platform.eval.workers import ChainWorker, PlayTableFactory, WorkerPool

ENV = PlayTableConfig(image_size_static=32, image_size_gripper=32)
CHUNK = (10, 7)


class ScriptedOracle:
    """Says a task succeeded after `after` steps of it: drives the protocol deterministically."""

    def __init__(self, after: dict[str, int]) -> None:
        self.after, self.steps = after, 0

    def get_task_info_for_set(self, start_info, end_info, tasks):
        self.steps += 1
        (task,) = tasks
        return {task} if self.steps >= self.after.get(task, 10**9) else set()


class ScriptedWorker(ChainWorker):
    """A play-table worker whose oracle is scripted (success times per task)."""

    AFTER = {"open_drawer": 3, "turn_on_led": 12}

    def __init__(self, env_factory) -> None:
        super().__init__(env_factory)
        self.oracle = ScriptedOracle(self.AFTER)

    def start_task(self, task):
        self.oracle.steps = 0
        return super().start_task(task)


class RecordingPolicy:
    """act_fn with a reset hook that logs which rows started a new instruction."""

    def __init__(self) -> None:
        self.resets: list[list[bool]] = []
        self.calls = 0

    def reset(self, rows: np.ndarray) -> None:
        self.resets.append(rows.tolist())

    def __call__(self, obs, texts, noise):
        self.calls += 1
        out = np.zeros((len(texts),) + CHUNK, dtype=np.float32)
        out[..., 6] = 1.0
        return out


def _chains() -> list[Chain]:
    state = {"led": 0, "lightbulb": 0, "slider": "right", "drawer": "closed"}
    return [Chain(0, state, ("open_drawer", "turn_on_led", "move_slider_left"), 1),
            Chain(1, state, ("turn_on_led", "open_drawer"), 2)]


def test_policy_is_reset_before_the_first_prediction_of_every_instruction():
    pool = WorkerPool(lambda: (PlayTableFactory(ENV),), 2, use_ray=False, worker_cls=ScriptedWorker)
    policy = RecordingPolicy()
    out = run_chains(_chains(), pool, policy, CHUNK, str, 20, 10, seed=0, progress=False)
    logs = {c["chain"]: c["log"] for c in out["chains"]}
    # chain 0: open_drawer in 3 steps, turn_on_led in 12 (two chunks), slider never (20 steps)
    assert logs[0] == [("open_drawer", True, 3), ("turn_on_led", True, 12), ("move_slider_left", False, 20)]
    assert logs[1] == [("turn_on_led", True, 12), ("open_drawer", True, 3)]
    # one reset per instruction started: 3 + 2, and only for the rows that started one
    assert out["metrics"]["eval/policy_resets"] == 5
    # two groups of one worker take turns: each chain's first prediction is a call of its own
    assert policy.resets[:2] == [[True], [True]]
    assert sum(sum(r) for r in policy.resets) == 5 and all(any(r) for r in policy.resets)
    m = out["metrics"]
    assert m["eval/sr_1"] == 1.0 and m["eval/sr_2"] == 1.0 and m["eval/sr_3"] == 0.0
    assert m["eval/avg_len"] == pytest.approx(2.0)
    assert m["eval/task/open_drawer"] == 1.0 and m["eval/task_n/open_drawer"] == 2
    assert m["eval/task/move_slider_left"] == 0.0 and m["eval/task_n/move_slider_left"] == 1


def test_a_play_table_config_still_builds_a_play_table_worker():
    w = ChainWorker(ENV)  # the foundation's signature: an env config, not a factory
    assert type(w.env).__name__ == "PlayTableEnv"


def test_eval_benchmark_is_calvin_env_for_calvin_data_and_the_play_table_for_play_data():
    from platform.benchmarks import eval_benchmark

    smoke = finalize(load_config("configs/playtable_smoke.yaml"))
    assert eval_benchmark(smoke).name == "playtable"
    cfg = finalize(load_config("configs/playtable_smoke.yaml", ["eval.benchmark=calvin_env"]))
    assert eval_benchmark(cfg).name == "calvin_env"
    cfg = finalize(load_config("configs/calvin_d.yaml"))
    assert eval_benchmark(cfg).name == "calvin_env"
    with pytest.raises(ConfigError, match="eval.sequences"):
        load_config(None, ["eval.sequences=calvin"])


@pytest.mark.parametrize("name,steps", [("calvin_abcd", 30000), ("calvin_d", 20000)])
def test_calvin_configs_carry_the_papers_settings(name, steps):
    cfg = finalize(load_config(f"configs/{name}.yaml"))
    m = cfg.model
    assert (m.image_size_static, m.image_size_gripper) == (224, 84)
    assert (m.aug_shift_static, m.aug_shift_gripper) == (10, 4)
    assert m.action_chunk == 10 and m.encoder.goal_encoder == "clip"
    assert cfg.train.max_steps == steps and cfg.train.batch_vis == 512 and cfg.train.lr == 1e-4
    assert cfg.eval.num_chains == 1000 and cfg.eval.max_steps_per_task == 360
    assert cfg.data.benchmark == "calvin" and cfg.data.calvin.action_chunk == 10


def test_calvin_env_evaluation_without_calvin_env_is_a_clear_config_error():
    try:
        import calvin_env  # noqa: F401

        pytest.skip("calvin_env is installed")
    except ImportError:
        pass
    from platform.evaluate import run_protocol

    cfg = finalize(load_config("configs/playtable_smoke.yaml",
                               ["eval.benchmark=calvin_env", "eval.num_chains=2"]))
    with pytest.raises(ConfigError, match="calvin_env"):
        run_protocol(object(), cfg, use_ray=False)


@pytest.mark.slow
def test_full_mdt_evaluation_on_the_play_table_through_ray_reports_calvins_metrics(ray_local,
                                                                                    torch_one_thread):
    import torch

    from models.registry import build_policy
    from platform.evaluate import evaluate_policy

    cfg = finalize(load_config("configs/playtable_smoke.yaml", [
        "eval.num_chains=3", "eval.max_steps_per_task=20", "eval.num_workers=2",
        "env.image_size_static=96", "env.image_size_gripper=64"]))
    torch.manual_seed(0)
    result = evaluate_policy(build_policy(cfg.policy, cfg.model), cfg, use_ray=True)
    assert result["eval/num_chains"] == 3
    assert {f"eval/sr_{i}" for i in range(1, 6)} <= set(result)
    assert result["eval/avg_len"] == pytest.approx(sum(result[f"eval/sr_{i}"] for i in range(1, 6)))
    assert any(k.startswith("eval/task/") for k in result)
    assert result["eval/policy_resets"] >= 3 and len(result["details"]) == 3


class ExpertChainWorker(ChainWorker):
    """The play table's scripted expert acts instead of the policy (re-planned every step)."""

    def start_task(self, task):
        from platform.envs.playtable.expert import ScriptedExpert

        self.expert = ScriptedExpert(self.env)
        self.expert.reset(task, np.random.default_rng(0))
        return super().start_task(task)

    def run_chunk(self, actions, max_steps):
        act = self.expert.act(None) if not self.expert.done else np.r_[np.zeros(6), 1.0]
        return super().run_chunk(np.asarray([act]), min(1, max_steps))


@pytest.mark.slow
def test_the_play_table_expert_completes_official_calvin_chains():
    """Feasibility of CALVIN's own chains on the play table, with its 34-task expert."""
    from platform.calvin import rules as CR
    from platform.calvin import sequences as CS
    from platform.envs.playtable import tasks as T

    if not set(CR.TASKS) <= set(T.TASKS):
        pytest.skip(f"the play table has {len(T.TASKS)} of CALVIN's 34 tasks")
    chains = []
    for i in range(3):  # the first three of CALVIN's 1000
        state, tasks = CS.get_sequence(i)
        chains.append(Chain(i, state, tasks, CS.initial_condition_seed(state)))
    env = PlayTableConfig(image_size_static=32, image_size_gripper=32, task_set="all")
    pool = WorkerPool(lambda: (PlayTableFactory(env),), 1, use_ray=False, worker_cls=ExpertChainWorker)
    out = run_chains(chains, pool, lambda o, t, n: np.zeros((len(t),) + CHUNK, np.float32), CHUNK,
                     str, 360, 10, seed=0, progress=False)
    lengths = [c["successes"] for c in out["chains"]]
    assert sum(lengths) >= 12, lengths  # 15 tasks in all; the expert is scripted, not perfect
