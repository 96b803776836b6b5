"""One rank of a data-parallel run: what a Ray Train worker adds to `platform.train._train`.

`train.num_workers` = N > 1 runs `platform.train.ray_worker` on N Ray Train workers
(`platform/train_ray.py` starts them); each builds a `RankContext`, which gives `_train` the
pieces that differ from one process:

- **Data**: every rank draws step s's global batch and keeps its slice
  (`platform/data/batching.py`, `shard_batch`).
- **Randomness**: per-sample draws (noise levels, action noise, image shifts, MGF masks) are
  made for the whole global batch from a generator seeded like one process seeds step s, and
  each rank keeps its rows (`models/sharding.py`), so N ranks at B / N draw what one process at
  B draws. Torch's global generator -- dropout, and anything else that is not per sample --
  is seeded per (seed, step, rank) (`rank_seed`): masks differ between ranks, as they must, and
  therefore also from one process; with dropout 0 (the smoke presets) N workers reproduce one
  worker up to float summation order.
- **Losses and metrics**: DDP averages the gradients over the ranks; every loss part is a mean
  over equal slices, so the average is the global-batch mean, and CLA gathers the embeddings
  of all ranks (`models/mdt/cla.py`). Logged metrics are averaged over the ranks, so a
  non-finite value on one rank stops all of them at the same step.
- **Checkpoints**: rank 0 writes the step directory atomically (`write_checkpoint`, our layout)
  and reports it to Ray Train (`ray.train.report`, upload mode NO_UPLOAD: the directory is
  already under the run's storage); the other ranks take part in Lightning's save barrier and
  the report. After a worker dies, Ray Train restarts the gang, which resumes from the newest
  complete step directory (`RankContext.resume_point`).
- **Tracking**: rank 0 appends its metrics to `<run dir>/ddp/metrics.jsonl` (each (metric,
  step) once, also across restarts); the driver follows that file and hands the records to its
  own `on_metrics` (MLflow through RunTracking, or a Tune report), so one process writes MLflow.
"""

from __future__ import annotations

import hashlib
import json
import os
import socket
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from platform.checkpoint import write_checkpoint
from platform.data.batching import shard_batch
from platform.module import NonFiniteError, PolicyModule, StepBatches, to_play_batch
from platform.tracking_buffer import MetricsJournal
from platform.train_ray import EMA_DIGESTS, JOURNAL, NONFINITE, STARTS, ddp_dir


def rank_seed(seed: int, step: int, rank: int) -> int:
    """Torch's global seed on `rank` at `step`: distinct per (seed, step, rank)."""
    return int(np.random.SeedSequence([int(seed), int(step), int(rank)]).generate_state(1)[0])


def step_seed(seed: int, step: int) -> int:
    """The seed of step `step`'s per-sample draws: what PolicyModule seeds one process with."""
    return seed * 1_000_003 + step


class RankJournal(MetricsJournal):
    """Rank 0's metrics journal (platform/tracking_buffer.py's format), which the calling
    process follows: a gang restarted from a checkpoint recomputes steps it had logged."""

    def log_metrics(self, metrics: dict[str, Any], step: int) -> None:
        """Append what is new at `step` (NaN and inf kept)."""
        self.append(metrics, step)


class ShardedStepBatches(StepBatches):
    """StepBatches that yield this rank's slice of each step's global batch."""

    def __init__(self, sampler, start_step: int, max_steps: int, rank: int, world: int) -> None:
        super().__init__(sampler, start_step, max_steps)
        self.rank, self.world = rank, world

    def __iter__(self):
        for step in self.steps():
            yield to_play_batch(shard_batch(self.sampler.batch(step), self.rank, self.world))


class ShardedPolicyModule(PolicyModule):
    """PolicyModule on one rank: global-batch per-sample draws, per-rank dropout seeds, and
    metrics averaged over the ranks (module docstring)."""

    def __init__(self, policy, train_cfg, seed: int, rank: int, world: int) -> None:
        super().__init__(policy, train_cfg, seed)
        self.rank, self.world = rank, world

    def on_train_batch_start(self, batch, batch_idx: int) -> None:
        """Seed torch per (seed, step, rank): dropout and other non-per-sample draws."""
        torch.manual_seed(rank_seed(self.seed, self.global_step, self.rank))

    def training_step(self, batch, batch_idx: int) -> torch.Tensor:
        """PolicyModule's step with the per-sample draws of the global batch."""
        from models.sharding import SampleShard, sample_shard

        sizes = [p.actions.shape[0] * self.world for p in batch.parts()]
        shard = SampleShard(sizes, self.rank, self.world, step_seed(self.seed, self.global_step))
        with sample_shard(shard):
            return super().training_step(batch, batch_idx)

    def reduce_metrics(self, metrics: dict[str, float]) -> dict[str, float]:
        """The mean over the ranks (each a mean over an equal slice: the global-batch value)."""
        keys = sorted(metrics)
        values = torch.tensor([float(metrics[k]) for k in keys], dtype=torch.float64,
                              device=self.device)
        torch.distributed.all_reduce(values)
        return dict(zip(keys, (values / self.world).tolist(), strict=True))


def ema_digest(ema_state: dict[str, torch.Tensor]) -> str:
    """sha256 of the EMA weights' bytes, in key order."""
    h = hashlib.sha256()
    for name in sorted(ema_state):
        h.update(name.encode())
        h.update(ema_state[name].detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


class RankContext:
    """What `platform.train._train` needs to run as one rank of a Ray Train gang."""

    def __init__(self, run_dir: Path, invocation: str) -> None:
        """Read rank and world size from the Ray Train context; `invocation` names the driver's
        call (a restarted gang finds its own earlier start under it)."""
        import ray.train

        ctx = ray.train.get_context()
        self.rank, self.world = ctx.get_world_rank(), ctx.get_world_size()
        self.run_dir, self.invocation = Path(run_dir), invocation

    # -- the pieces _train swaps in --------------------------------------------------------------
    def module(self, policy, train_cfg, seed: int) -> ShardedPolicyModule:
        """The Lightning module of this rank."""
        return ShardedPolicyModule(policy, train_cfg, seed, self.rank, self.world)

    def batches(self, sampler, start_step: int, max_steps: int) -> ShardedStepBatches:
        """This rank's slices of the steps start_step .. max_steps - 1."""
        return ShardedStepBatches(sampler, start_step, max_steps, self.rank, self.world)

    def trainer_args(self, use_gpu: bool) -> dict:
        """L.Trainer arguments: Ray's DDP strategy and cluster environment on this worker's device."""
        from ray.train.lightning import RayDDPStrategy, RayLightningEnvironment

        # find_unused_parameters: a policy may leave a head without gradient in every step (CLA
        # when the data has no language windows, batch_lang 0); plain DDP would then stop
        return {"accelerator": "gpu" if use_gpu else "cpu", "devices": "auto",
                "strategy": RayDDPStrategy(find_unused_parameters=True),
                "plugins": [RayLightningEnvironment()],
                "use_distributed_sampler": False}  # each rank slices the step's batch itself

    def prepare(self, trainer):
        """ray.train.lightning.prepare_trainer."""
        from ray.train.lightning import prepare_trainer

        return prepare_trainer(trainer)

    def callbacks(self) -> list:
        """Lightning callbacks of every rank: the EMA check at the end."""
        import lightning as L

        rank_ctx = self

        class EMAAgreement(L.Callback):
            """At the end of training every rank's EMA weights must be the same bytes."""

            def on_train_end(self, trainer, module) -> None:
                digests = [None] * rank_ctx.world
                torch.distributed.all_gather_object(digests, ema_digest(module.ema_state))
                if rank_ctx.rank == 0:
                    out = {"step": trainer.global_step, "world": rank_ctx.world, "digests": digests}
                    (ddp_dir(rank_ctx.run_dir) / EMA_DIGESTS).write_text(json.dumps(out, indent=1))
                if len(set(digests)) != 1:
                    raise RuntimeError(f"EMA weights differ between ranks at step {trainer.global_step}: {digests}")

        return [EMAAgreement()]

    def resume_point(self, resume: bool, last: Path | None) -> tuple[bool, Path | None]:
        """(resume?, checkpoint) for this start of the rank.

        The first start of an invocation follows `--resume`. A gang that Ray Train restarted
        after a failure resumes from the run's newest complete checkpoint (`last`, our atomic
        LATEST): that is the one Ray Train registered last (`ray.train.get_checkpoint`), or one
        step directory newer when a worker died between rank 0's write and the report.
        """
        import ray.train

        reported = ray.train.get_checkpoint()
        folder = ddp_dir(self.run_dir)
        earlier = [json.loads(line) for line in (folder / STARTS).read_text().splitlines()
                   if line.strip()] if (folder / STARTS).is_file() else []
        restarted = reported is not None or any(
            r.get("invocation") == self.invocation and r["rank"] == self.rank for r in earlier)
        if restarted:
            resume, last = True, last or (Path(reported.path) if reported is not None else None)
        record = {"rank": self.rank, "world": self.world, "pid": os.getpid(), "host": socket.gethostname(),
                  "ts": time.time(), "invocation": self.invocation, "restart": restarted,
                  "from": last.name if resume and last is not None else None}
        with open(folder / STARTS, "a") as f:  # which process is which rank, per start
            f.write(json.dumps(record) + "\n")
        return resume, last

    def write_checkpoint(self, ckpt_root: Path, step: int, weights: dict, config_yaml: str,
                         stats: dict, trainer_save=None) -> Path:
        """`platform.checkpoint.write_checkpoint` on rank 0, then the directory is reported to
        Ray Train by every rank (a collective, as Lightning's save barrier is)."""
        import ray.train

        final = Path(ckpt_root) / f"step_{step:07d}"
        if self.rank == 0:
            final = write_checkpoint(ckpt_root, step, weights, config_yaml, stats, trainer_save=trainer_save)
        elif trainer_save is not None:
            trainer_save(Path(ckpt_root) / f".rank{self.rank}_unused.ckpt")  # Lightning writes on rank 0 only
        checkpoint = ray.train.Checkpoint.from_directory(str(final)) if self.rank == 0 else None
        ray.train.report({"step": step}, checkpoint=checkpoint, checkpoint_dir_name=final.name,
                         checkpoint_upload_mode=ray.train.CheckpointUploadMode.NO_UPLOAD)
        return final

    # -- the run -------------------------------------------------------------------------------
    def run(self, train_fn) -> None:
        """`train_fn(on_metrics)` on this rank: rank 0 journals its metrics; a non-finite step
        is recorded for the driver instead of raised, so Ray does not restart a run that would
        fail at the same step again."""
        folder = ddp_dir(self.run_dir)
        folder.mkdir(parents=True, exist_ok=True)
        journal = RankJournal(folder / JOURNAL) if self.rank == 0 else None
        try:
            train_fn(journal.log_metrics if journal is not None else None)
        except NonFiniteError as err:
            if self.rank == 0:
                (folder / NONFINITE).write_text(json.dumps(
                    {"step": err.step, "what": err.what, "metrics": err.metrics}))
        finally:
            if journal is not None:
                journal.close()
