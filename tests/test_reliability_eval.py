"""A checkpoint scores the same on a laptop and on a cluster: a small MDT trained here gives
identical per-chain results (successes, steps and the robot state each chain ends in) with 1
and 2 Ray evaluation workers and different driver thread counts (issue 16, item 8)."""

from __future__ import annotations

import pytest

from platform.benchmarks import finalize
from platform.config import load_config
from tests.fixtures.calvin_official import write_official_calvin_split

pytestmark = pytest.mark.slow

TINY = ["data.benchmark=calvin", "model.image_size_static=32", "model.image_size_gripper=32",
        "model.mgf.image_size=32", "model.mgf.patch_size=8", "model.aug_shift_static=2",
        "model.aug_shift_gripper=2", "train.max_steps=4", "train.batch_vis=4", "train.batch_lang=2",
        "train.checkpoint_every=4", "train.warmup_steps=2", "train.num_threads=1"]
EVAL = ["eval.benchmark=playtable", "eval.sequences=playtable", "eval.num_chains=3",
        "eval.max_steps_per_task=20", "env.image_size_static=32", "env.image_size_gripper=32"]


class Probe:
    """An eval worker that only reports its process's torch thread count."""

    def torch_threads(self) -> int:
        import torch

        return torch.get_num_threads()


def test_worker_actors_get_the_configured_torch_threads_whatever_ray_reserves(ray_local):
    from platform.eval.workers import WorkerPool

    for threads in (1, 2):
        pool = WorkerPool(lambda: (), 1, use_ray=True, worker_cpus=2, worker_cls=Probe, worker_threads=threads)
        try:
            results, failed = pool.call([(0, "torch_threads", ())])
        finally:
            pool.close()
        assert not failed and results[0] == threads


def test_a_trained_mdt_scores_the_same_with_1_and_2_workers(ray_local, tmp_path):
    import torch

    from platform.evaluate import evaluate_checkpoint
    from platform.train import train

    root = tmp_path / "calvin"
    write_official_calvin_split(root, image_size=32, gripper_size=32, validation=False)
    base = [f"data.calvin.path={root}", *TINY]
    ckpt = train(finalize(load_config(None, base)), tmp_path / "run")

    def chains(workers: int, driver_threads: int, batched: bool = False, groups: int = 2) -> list:
        torch.set_num_threads(driver_threads)  # what the process happens to have: must not matter
        cfg = finalize(load_config(None, base + EVAL + [f"eval.num_workers={workers}",
                                                        f"eval.batched_inference={str(batched).lower()}",
                                                        f"eval.pipeline_groups={groups}"]))
        details = evaluate_checkpoint(ckpt, cfg)["details"]
        return [(d["chain"], d["successes"], d["log"], d["final_robot_obs"]) for d in details]

    threads = torch.get_num_threads()
    try:
        one, two = chains(1, 2), chains(2, 1)
        assert one == two
        assert all(len(c[3]) == 15 for c in one)
        # the control: batching the workers' rows into one call (one group) moves the last
        # float bits, and the rollouts show it, which is what per-row inference prevents
        assert chains(1, 1, batched=True) != chains(2, 1, batched=True, groups=1)
    finally:
        torch.set_num_threads(threads)
