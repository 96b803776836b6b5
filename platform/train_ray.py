"""Data-parallel training of one run on Ray Train: `train.num_workers` = N > 1.

`fit_on_ray` starts a `ray.train.torch.TorchTrainer` (Ray Train V2, the default of the Ray we
pin) whose N workers each run `platform.train.ray_worker`: Lightning with Ray's
`RayDDPStrategy` and `RayLightningEnvironment` (`prepare_trainer`), gloo on CPU workers, NCCL
with `train.use_gpu`. What changes on a rank is in `platform/ddp.py`.

- **Resources**: `ScalingConfig(num_workers=N, use_gpu, resources_per_worker)`; Ray Train
  reserves the gang as one placement group (one bundle per worker, PACK), on this machine's
  Ray or on the cluster of `--ray-address` (every node needs the project, the data and the run
  directory at the same path: README, "Deployment").
- **Storage**: the run directory is the Ray Train experiment directory (`storage_path` = its
  parent, `name` = its name), so the step directories rank 0 writes under `checkpoints/` are
  Ray Train's own checkpoints: nothing is copied. Ray's bookkeeping of an earlier invocation is
  removed first -- `--resume` (ours, from `checkpoints/LATEST`, whatever the world size was)
  decides where a new invocation starts.
- **Faults**: `FailureConfig(max_failures=train.max_failures)`: a dead worker makes Ray Train
  restart the gang, which resumes from the newest complete checkpoint (platform/ddp.py).
- **Metrics**: this process follows rank 0's journal and calls `on_metrics` itself, in the
  calling thread (a Tune trial's `tune.report` works as it does for one process), so MLflow is
  written by one process only, each step once.
"""

from __future__ import annotations

import json
import os
import threading
import uuid
from collections.abc import Callable
from pathlib import Path

from platform.config import ExperimentConfig, dump_yaml

# torch, lightning and ray are imported inside the functions: the sweep driver sizes its trials
# with gang_resources and needs none of them. The process that starts the gang never imports
# lightning (platform.module, platform.ddp) either: only the workers train, and importing it
# costs 5-7 s of CPU here (torchmetrics alone pulls in scipy.signal, transformers, matplotlib)

RAY_BOOKKEEPING = ("checkpoint_manager_snapshot.json",)  # Ray Train V2's state in the experiment dir
FOLLOW_S = 0.5  # how often the driver looks at rank 0's journal
DDP_DIR = "ddp"  # inside the run directory: the rank-0 journal and the record of each start
JOURNAL = "metrics.jsonl"
STARTS = "starts.jsonl"
NONFINITE = "nonfinite.json"
EMA_DIGESTS = "ema_digests.json"


def ddp_dir(run_dir: Path) -> Path:
    """Where a data-parallel run keeps its rank-0 journal and records."""
    return Path(run_dir) / DDP_DIR


def read_records(path: Path, offset: int = 0) -> tuple[list[dict], int]:
    """The complete journal lines after byte `offset`, and the offset after them."""
    if not Path(path).is_file():
        return [], offset
    with open(path, "rb") as f:
        f.seek(offset)
        data = f.read()
    end = data.rfind(b"\n") + 1  # a line still being written waits for the next call
    records = [json.loads(line) for line in data[:end].splitlines() if line.strip()]
    return records, offset + end


def worker_resources(cfg: ExperimentConfig) -> dict[str, float]:
    """The Ray resources of one worker: train.resources_per_worker, else 1 CPU (+ 1 GPU)."""
    res = {k: float(v) for k, v in cfg.train.resources_per_worker.items()}
    if not res:
        res = {"CPU": 1.0}
    if cfg.train.use_gpu:
        res.setdefault("GPU", 1.0)
    return res


def gang_resources(cfg: ExperimentConfig) -> dict[str, float]:
    """What one training run reserves in all: its workers' resources times num_workers."""
    return {k: v * cfg.train.num_workers for k, v in worker_resources(cfg).items()}


def scaling_config(cfg: ExperimentConfig):
    """ray.train.ScalingConfig of the run."""
    import ray.train

    return ray.train.ScalingConfig(num_workers=cfg.train.num_workers, use_gpu=cfg.train.use_gpu,
                                   resources_per_worker=worker_resources(cfg), placement_strategy="PACK")


def _check_v2() -> None:
    from ray.train.v2._internal.constants import is_v2_enabled

    if not is_v2_enabled():
        raise RuntimeError("data-parallel training needs Ray Train V2 (the default): unset "
                           "RAY_TRAIN_V2_ENABLED=0")


def fit_on_ray(cfg: ExperimentConfig, run_dir: Path, resume: bool, on_metrics: Callable | None,
               worker: Callable[[dict], None]) -> Path:
    """Train `cfg` with `cfg.train.num_workers` Ray Train workers each running `worker`;
    return the final checkpoint directory (the caller holds the run-dir lock)."""
    import ray.train
    from ray.train.torch import TorchConfig, TorchTrainer

    from platform.checkpoint import latest_checkpoint
    from platform.cluster import init_ray

    init_ray()  # a local Ray, or the cluster of --ray-address / RAY_ADDRESS
    _check_v2()
    # Ray Train V2 tees print() into its logger as well: every progress line came out twice.
    # Set here, the driver's value reaches the controller and the workers
    os.environ.setdefault("RAY_TRAIN_ENABLE_PRINT_PATCH", "0")
    run_dir = Path(run_dir).resolve()  # the workers' working directory is not ours
    run_dir.mkdir(parents=True, exist_ok=True)
    for name in RAY_BOOKKEEPING:  # an earlier invocation's: this one starts where --resume says
        (run_dir / name).unlink(missing_ok=True)
    folder = ddp_dir(run_dir)
    folder.mkdir(parents=True, exist_ok=True)
    for name in (JOURNAL, NONFINITE):  # this invocation's records only
        (folder / name).unlink(missing_ok=True)
    tc = cfg.train
    trainer = TorchTrainer(
        worker,
        train_loop_config={"config_yaml": dump_yaml(cfg), "run_dir": str(run_dir), "resume": resume,
                           "invocation": uuid.uuid4().hex},
        torch_config=TorchConfig(backend="nccl" if tc.use_gpu else "gloo"),
        scaling_config=scaling_config(cfg),
        run_config=ray.train.RunConfig(
            name=run_dir.name, storage_path=str(run_dir.parent),
            failure_config=ray.train.FailureConfig(max_failures=tc.max_failures),
            # our checkpoints are pruned by write_checkpoint (keep 2); Ray deletes none
            checkpoint_config=ray.train.CheckpointConfig(num_to_keep=None),
        ),
    )
    print(f"[train] {cfg.name} seed{cfg.seed}: {tc.num_workers} Ray Train workers "
          f"({worker_resources(cfg)} each), batch {tc.batch_vis}+{tc.batch_lang} split "
          f"{tc.batch_vis // tc.num_workers}+{tc.batch_lang // tc.num_workers} per worker", flush=True)
    outcome: dict = {}

    def fit() -> None:
        try:
            outcome["result"] = trainer.fit()
        except BaseException as err:  # handed to the calling thread
            outcome["error"] = err

    thread = threading.Thread(target=fit, name=f"ray-train-{run_dir.name}", daemon=True)
    thread.start()
    offset = 0
    while True:
        alive = thread.is_alive()
        records, offset = read_records(folder / JOURNAL, offset)
        for rec in records:
            if on_metrics is not None:
                on_metrics(rec["metrics"], rec["step"])
        if not alive:
            break
        thread.join(FOLLOW_S)
    if "error" in outcome:
        raise outcome["error"]
    if (folder / NONFINITE).is_file():  # recorded by rank 0; its metrics came through the journal
        from platform.module import NonFiniteError  # lightning: only on this path

        bad = json.loads((folder / NONFINITE).read_text())
        raise NonFiniteError(bad["step"], bad["what"], bad["metrics"])
    final = latest_checkpoint(run_dir / "checkpoints")
    assert final is not None, f"{run_dir}: Ray Train finished without a checkpoint"
    return final
