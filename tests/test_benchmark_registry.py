"""The benchmark registry: a benchmark defined here (its config section, a tiny reader, an env
and a protocol) is registered at run time and trained and evaluated through the platform's
own `train` and `evaluate`, with no platform module changed."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import pytest

from platform import benchmarks
from platform.benchmarks import Benchmark, Metrics, with_model_window
from platform.config import ConfigError, ExperimentConfig, dump_yaml, from_yaml, load_config

IMG = 32


@dataclass
class ToyDataConfig:
    """The toy benchmark's own config section, `data.toy`."""

    frames: int = 120
    action_chunk: int = 10  # filled from the model by the benchmark's finalize
    foresight: int = 3
    goal: float = 0.5  # the env's success threshold on the first action dimension's sum


class ToyDataset:
    """One segment of random frames whose actions push dimension 0 forward: the Sample contract
    (platform/data/keys.py) as PlayBatchSampler and train() read it."""

    def __init__(self, cfg: ToyDataConfig) -> None:
        self.cfg = cfg
        rng = np.random.default_rng(0)
        n = cfg.frames
        self.images = rng.integers(0, 255, (n, IMG, IMG, 3), dtype=np.uint8)
        self.robot_obs = rng.normal(size=(n, 15)).astype(np.float32)
        self.actions = np.clip(rng.normal(0.5, 0.1, (n, 7)), -1, 1).astype(np.float32)
        self.len_vis = n - cfg.action_chunk + 1
        self.lang_text = ["push forward"]
        self.lang_start = np.array([0])
        self.lang_last_start = np.array([self.len_vis - 1])

    @property
    def len_lang(self) -> int:
        return len(self.lang_text)

    def vis_start(self, index: np.ndarray) -> np.ndarray:
        return np.asarray(index)

    def statistics(self) -> dict:
        return {"robot_obs": {"mean": self.robot_obs.mean(0).tolist(), "std": self.robot_obs.std(0).tolist()},
                "act_min_bound": [-1.0] * 7, "act_max_bound": [1.0] * 7}

    def sample_batch(self, frame_ids, rng, lang_indices=None) -> dict:
        from platform.data import keys as K

        t = np.asarray(frame_ids, dtype=np.int64)
        last = len(self.images) - 1
        future, goal = np.minimum(t + self.cfg.foresight, last), np.minimum(t + 20, last)
        labelled = lang_indices is not None
        return {
            K.RGB_STATIC: self.images[t], K.RGB_GRIPPER: self.images[t], K.ROBOT_OBS: self.robot_obs[t],
            K.ACTIONS: self.actions[t[:, None] + np.arange(self.cfg.action_chunk)],
            K.GOAL_RGB_STATIC: self.images[goal], K.FUTURE_RGB_STATIC: self.images[future],
            K.FUTURE_RGB_GRIPPER: self.images[future], K.FRAME_ID: t,
            K.LANG_TEXT: ["push forward" if labelled else ""] * len(t), K.HAS_LANG: np.full(len(t), labelled),
        }


class ToyWorker:
    """A one-dimensional env: success once the executed actions' first components add up to
    the goal."""

    def __init__(self, goal: float) -> None:
        self.goal, self.pos = goal, 0.0

    def start_episode(self, seed: int) -> dict:
        self.pos = 0.0
        return self._obs()

    def _obs(self) -> dict:
        return {"rgb_static": np.full((IMG, IMG, 3), 128, np.uint8), "rgb_gripper": np.zeros((IMG, IMG, 3), np.uint8),
                "robot_obs": np.full(15, self.pos, np.float32)}

    def run_chunk(self, actions, max_steps: int):
        steps = 0
        for a in np.asarray(actions)[:max_steps]:
            self.pos += float(np.clip(a[0], -1, 1)) * 0.1
            steps += 1
            if self.pos >= self.goal:
                return self._obs(), True, steps
        return self._obs(), False, steps


@dataclass
class ToyRollouts:
    """The toy protocol for the platform's rollout scheduler: episodes of at most 30 steps."""

    noun: str = "episodes"

    def begin(self, job: int):
        return {"steps": 0, "success": False}, [("start_episode", (job,))]

    def started(self, state, obs):
        return obs

    def instruction(self, state) -> str:
        return "push forward"

    def chunk_steps(self, state, execute_steps: int) -> int:
        return min(30 - state["steps"], execute_steps)

    def advance(self, state, obs, success, steps):
        state["steps"] += steps
        state["success"] = success
        return [] if success or state["steps"] >= 30 else None

    def noise_rng(self, job: int):
        return np.random.default_rng([job, 5])

    def prefers(self, job, last) -> bool:
        return False


def toy_finalize(cfg: ExperimentConfig) -> ExperimentConfig:
    return dataclasses.replace(cfg, data=dataclasses.replace(
        cfg.data, ext={**cfg.data.ext, "toy": with_model_window(cfg.data.toy, cfg)}))


def toy_evaluate(act_fn, chunk_shape, cfg: ExperimentConfig, use_ray: bool) -> dict:
    from platform.eval.scheduler import run_rollouts
    from platform.eval.workers import WorkerPool

    pool = WorkerPool(lambda: (cfg.data.toy.goal,), 2, use_ray=use_ray, worker_cls=ToyWorker)
    try:
        res = run_rollouts(list(range(cfg.eval.num_chains)), pool, act_fn, chunk_shape,
                           cfg.eval.execute_steps, ToyRollouts(), progress=False)
    finally:
        pool.close()
    details = [dict(s) for s in res.states]
    rate = float(np.mean([d["success"] for d in details]))
    return {"metrics": {"eval/toy_success": rate, "eval/env_steps": res.env_steps}, "details": details}


PREPARED = []
TOY = Benchmark(
    name="toy", summary="a benchmark defined in a test",
    dataset=lambda cfg: ToyDataset(cfg.data.toy),
    prepare=lambda cfg, parallel: PREPARED.append(cfg.data.toy.frames),
    finalize=toy_finalize, evaluate=toy_evaluate,
    metrics=lambda cfg: Metrics("eval/toy_success", ("eval/toy_success",)),
    report=lambda result: [f"[eval] toy success {result['metrics']['eval/toy_success']:.2f}"],
    sections={"data.toy": ToyDataConfig},
)

SETS = ["data.benchmark=toy", "data.toy.frames=90", "model.image_size_static=32", "model.image_size_gripper=32",
        "model.mgf.image_size=32", "model.mgf.patch_size=8", "model.aug_shift_static=2", "model.aug_shift_gripper=2",
        "train.max_steps=4", "train.batch_vis=4", "train.batch_lang=2", "train.log_every=2",
        "train.checkpoint_every=2", "train.warmup_steps=1", "train.num_threads=1", "eval.num_chains=3"]


@pytest.fixture
def toy():
    benchmarks.register(TOY)
    yield TOY
    benchmarks.unregister("toy")


def test_a_registered_benchmark_brings_its_config_section(toy):
    cfg = benchmarks.finalize(load_config("configs/playtable_smoke.yaml", SETS))
    assert cfg.data.toy.frames == 90 and cfg.data.toy.action_chunk == cfg.model.action_chunk
    assert from_yaml(dump_yaml(cfg)) == cfg  # saved with the run, read back as typed
    with pytest.raises(ConfigError, match="data.toy.frame"):
        load_config("configs/playtable_smoke.yaml", ["data.toy.frame=3"])
    assert benchmarks.metrics(cfg).primary == "eval/toy_success"


def test_train_and_evaluate_run_a_benchmark_defined_outside_the_platform(toy, tmp_path, torch_one_thread):
    from platform.train import run_experiment

    PREPARED.clear()
    cfg = benchmarks.finalize(load_config("configs/playtable_smoke.yaml", SETS + [f"output_dir={tmp_path}"]))
    result = run_experiment(cfg, tmp_path / "run", evaluate=False)
    assert PREPARED == [90]  # the benchmark was asked to prepare its data
    from platform.evaluate import evaluate_checkpoint

    metrics = evaluate_checkpoint(result["checkpoint"], cfg, use_ray=False)
    assert 0.0 <= metrics["eval/toy_success"] <= 1.0 and len(metrics["details"]) == 3
    assert metrics["eval/env_steps"] == sum(d["steps"] for d in metrics["details"])


def test_unknown_and_dataless_benchmarks_are_config_errors():
    with pytest.raises(ConfigError, match="did you mean 'playtable'"):
        benchmarks.finalize(load_config(None, ["data.benchmark=playtabel"]))
    with pytest.raises(ConfigError, match="has no training data"):
        benchmarks.finalize(load_config(None, ["data.benchmark=calvin_env"]))
    with pytest.raises(ConfigError, match="has no evaluation protocol"):
        benchmarks.finalize(load_config(None, ["eval.benchmark=calvin"]))


def test_every_built_in_benchmark_is_registered_with_its_parts():
    assert set(benchmarks.names()) >= {"playtable", "calvin", "calvin_env", "libero"}
    assert benchmarks.get("calvin").evaluate is None and benchmarks.get("calvin").evaluated_by == "calvin_env"
    assert benchmarks.get("calvin_env").dataset is None
    assert benchmarks.get("playtable").prepare is not None
