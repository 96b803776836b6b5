"""Train a policy: `python -m platform.train configs/<x>.yaml [--set a.b=v ...] [--resume]`.

Collects the play-table dataset first if it is missing, trains with Lightning, writes atomic
checkpoints, evaluates the final EMA weights with the benchmark's protocol (unless
`--no-eval`), and records everything in one MLflow run.
"""

from __future__ import annotations

import argparse
import errno
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path

from platform import benchmarks
from platform.cli import add_cluster_args, apply_cluster_args, cli_config
from platform.config import ExperimentConfig, dump_yaml
from platform.paths import resolve_path

MetricsFn = Callable[[dict[str, float], int], None]
NO_SPACE_EXIT = 3  # a full disk (1: a non-finite loss, 2: bad input or a missing server)


def default_run_dir(cfg: ExperimentConfig) -> Path:
    """`runs/<name>/seed<k>` under the repo root."""
    return resolve_path(cfg.output_dir) / cfg.name / f"seed{cfg.seed}"


def build_sampler(cfg: ExperimentConfig):
    """The dataset and its deterministic step-indexed batch sampler."""
    from platform.data.batching import PlayBatchSampler
    from platform.data.windows import check_language

    dataset = benchmarks.dataset(cfg)
    check_language(dataset, cfg.train.batch_lang)  # no language lost without a word
    batch_lang = cfg.train.batch_lang if dataset.len_lang > 0 else 0
    sampler = PlayBatchSampler(dataset, cfg.train.batch_vis, batch_lang, seed=cfg.seed)
    return dataset, sampler


def init_weights_from(policy, source: str, which: str = "ema") -> Path:
    """Load another checkpoint's weights ("ema" or "weights") into `policy`; strict by name and
    shape, so a changed architecture stops with the offending keys named. Returns the dir."""
    from platform.checkpoint import fit_state_dict, load_weights, resolve_checkpoint_dir

    ckpt = resolve_checkpoint_dir(resolve_path(source))
    saved = load_weights(ckpt)
    key = which if saved.get(which) is not None else "weights"
    fit_state_dict(policy, saved[key], f"train.init_from {ckpt / 'policy.pt'} (key {key!r})",
                   "this policy (the one this config builds)")
    print(f"[train] initialised from {ckpt} ({which} weights)", flush=True)
    return ckpt


def _make_callback(cfg, run_dir: Path, config_yaml: str, stats: dict, on_metrics: MetricsFn | None,
                   write=None):
    import lightning as L

    from platform.checkpoint import write_checkpoint

    write = write or write_checkpoint  # data-parallel ranks: platform.ddp.RankContext.write_checkpoint

    class RunCallback(L.Callback):
        """Progress lines, metrics to the tracker and atomic checkpoints."""

        def __init__(self) -> None:
            self.t0 = time.time()
            self.first_step = 0

        def on_train_start(self, trainer, module) -> None:
            # a resumed run starts at its checkpoint's step: its speed counts from there
            self.t0, self.first_step = time.time(), trainer.global_step

        def save(self, trainer, module) -> None:
            step = trainer.global_step
            write(
                run_dir / "checkpoints", step,
                {**module.export_weights(), "policy": cfg.policy, "model_preset": cfg.model_preset},
                # the full state (optimiser, scheduler, EMA), which --resume needs; saying so
                # also silences Lightning's "`weights_only` was not set" line at every save
                config_yaml, stats, trainer_save=lambda p: trainer.save_checkpoint(p, weights_only=False),
            )

        def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx) -> None:
            step = trainer.global_step  # already counts this step
            tc = cfg.train
            if step % tc.log_every == 0 or step == tc.max_steps:
                metrics = dict(module.last_metrics)
                elapsed = time.time() - self.t0
                done = step - self.first_step
                metrics["train/steps_per_s"] = done / max(elapsed, 1e-9) if done else 0.0
                if on_metrics is not None:
                    on_metrics(metrics, step)
                if trainer.is_global_zero:  # one progress line per step, from rank 0 of a gang
                    parts = " ".join(
                        f"{k.split('/')[-1]}={v:.4f}" for k, v in metrics.items() if "loss" in k
                    )
                    print(f"[train {cfg.name} seed{cfg.seed}] step {step}/{tc.max_steps} {parts} "
                          f"({elapsed:.0f}s)", flush=True)
            if step % tc.checkpoint_every == 0 and step < tc.max_steps:
                self.save(trainer, module)

        def on_train_end(self, trainer, module) -> None:
            self.save(trainer, module)

    return RunCallback()


def train(
    cfg: ExperimentConfig,
    run_dir: Path,
    resume: bool = False,
    on_metrics: MetricsFn | None = None,
) -> Path:
    """Train `cfg` in `run_dir`; return the final checkpoint directory.

    With `resume`, training continues from the newest checkpoint's step with the same data
    order (batches are a function of (seed, step)) and the restored optimiser, scheduler, EMA.
    """
    from platform.locks import exclusive_dir

    with exclusive_dir(run_dir, "train", resume=resume):  # a second process stops at once
        if cfg.train.num_workers > 1:  # data parallel on Ray Train (platform/train_ray.py)
            from platform.train_ray import fit_on_ray

            build_sampler(cfg)  # the dataset (and its cache) once, here: N ranks would race to build it
            return fit_on_ray(cfg, run_dir, resume, on_metrics, ray_worker)
        return _train(cfg, run_dir, resume, on_metrics)


def ray_worker(config: dict) -> None:
    """One Ray Train worker of a data-parallel run: `_train` as rank k of N (platform/ddp.py)."""
    from platform.config import from_yaml
    from platform.ddp import RankContext

    run_dir = Path(config["run_dir"])
    cfg = from_yaml(config["config_yaml"], f"{run_dir}/config.yaml")
    ddp = RankContext(run_dir, config["invocation"])
    ddp.run(lambda on_metrics: _train(cfg, run_dir, config["resume"], on_metrics, ddp))


def _train(cfg: ExperimentConfig, run_dir: Path, resume: bool, on_metrics: MetricsFn | None,
           ddp=None) -> Path:
    import lightning as L
    import torch

    from models.registry import build_policy
    from platform.checkpoint import latest_checkpoint, remove_stale_temp_dirs, step_of
    from platform.module import NonFiniteError, PolicyModule, StepBatches

    if cfg.train.num_threads > 0:
        torch.set_num_threads(cfg.train.num_threads)
    run_dir.mkdir(parents=True, exist_ok=True)
    config_yaml = dump_yaml(cfg)
    if ddp is None or ddp.rank == 0:  # the run directory is rank 0's to write
        for tmp in remove_stale_temp_dirs(run_dir / "checkpoints") if (run_dir / "checkpoints").is_dir() else []:
            print(f"[train] removed {tmp.name}, left by an interrupted checkpoint write", flush=True)
        (run_dir / "config.yaml").write_text(config_yaml)
    dataset, sampler = build_sampler(cfg)
    stats = dataset.statistics()
    write_dataset_description(run_dir, cfg, dataset)

    torch.manual_seed(cfg.seed)
    policy = build_policy(cfg.policy, cfg.model)
    if cfg.train.init_from:
        init_weights_from(policy, cfg.train.init_from, cfg.train.init_weights)
    policy.set_normalization(stats)  # this dataset's statistics, also after init_from
    if getattr(getattr(cfg.model, "encoder", None), "lang_encoder", None) == "precomputed":
        from platform.data.lang_embeddings import shipped_lang_embeddings

        policy.set_lang_embeddings(*shipped_lang_embeddings(dataset))  # kept in the checkpoint
    _attach_frozen_caches(cfg, policy, sampler)
    module = (ddp.module if ddp else PolicyModule)(policy, cfg.train, cfg.seed)

    ckpt_path, start_step = None, 0
    # the newest complete checkpoint (an incomplete newer one is named and skipped); a fresh
    # run does not look, since a damaged old checkpoint is no reason to refuse to start over
    last = latest_checkpoint(run_dir / "checkpoints") if resume or ddp is not None else None
    if ddp is not None:  # a gang restarted by Ray Train resumes from the checkpoint it registered
        resume, last = ddp.resume_point(resume, last)
    if resume and last is not None and (last / "trainer.ckpt").is_file():
        ckpt_path = str(last / "trainer.ckpt")
        start_step = step_of(last)
        print(f"[train] resuming from {last} at step {start_step}", flush=True)
    elif resume:
        print(f"[train] --resume: no checkpoint in {run_dir / 'checkpoints'}, starting fresh")
    if start_step >= cfg.train.max_steps:
        print(f"[train] already trained to step {start_step}; nothing to do")
        return last

    loader = torch.utils.data.DataLoader(
        (ddp.batches if ddp else StepBatches)(sampler, start_step, cfg.train.max_steps),
        batch_size=None, **_loader_options(cfg),
    )
    placement = ddp.trainer_args(cfg.train.use_gpu) if ddp else {"accelerator": cfg.train.accelerator, "devices": 1}
    trainer = L.Trainer(
        max_steps=cfg.train.max_steps,
        max_epochs=-1,
        **placement,
        precision=cfg.train.precision,
        gradient_clip_val=cfg.train.grad_clip or None,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        callbacks=[_make_callback(cfg, run_dir, config_yaml, stats, on_metrics,
                                  ddp.write_checkpoint if ddp else None)] + (ddp.callbacks() if ddp else []),
        default_root_dir=str(run_dir),
    )
    if ddp is not None:
        trainer = ddp.prepare(trainer)
    try:
        # trainer.ckpt is our own file, written by this loop (optimiser, scheduler, EMA state:
        # not tensors only), so unpickling it in full (weights_only=False) is the right load
        trainer.fit(module, train_dataloaders=loader, ckpt_path=ckpt_path, weights_only=False)
    except NonFiniteError as err:  # log what the failing step computed (NaN included), then stop
        if on_metrics is not None:
            on_metrics(err.metrics, err.step)
        raise
    final = latest_checkpoint(run_dir / "checkpoints")
    assert final is not None
    return final


def _loader_options(cfg: ExperimentConfig) -> dict:
    """DataLoader workers, prefetch and pinned memory: on a GPU, batches are made ahead in
    worker processes and page-locked (train.gpu_num_workers, prefetch_factor, pin_memory)."""
    import torch

    tc = cfg.train
    gpu = torch.cuda.is_available() and tc.accelerator in ("auto", "gpu", "cuda")
    workers = tc.loader_workers or (tc.gpu_num_workers if gpu else 0)
    opts: dict = {"num_workers": workers, "pin_memory": tc.pin_memory == "on" or (tc.pin_memory == "auto" and gpu)}
    if workers > 0:
        opts["prefetch_factor"] = tc.prefetch_factor
    return opts


def _attach_frozen_caches(cfg: ExperimentConfig, policy, sampler) -> None:
    """Frozen encoders' outputs per dataset frame, built once and read with every batch
    (model.encoder.goal_cache, model.token_encoder.obs_cache; platform/frozen.py)."""
    import torch

    from platform.frozen import attach_frozen_caches

    gpu = torch.cuda.is_available() and cfg.train.accelerator in ("auto", "gpu", "cuda")
    cached = attach_frozen_caches(policy, sampler, device="cuda" if gpu else "cpu")
    if cached:
        print(f"[train] frozen-encoder outputs read from caches: {', '.join(cached)}", flush=True)


def write_dataset_description(run_dir: Path, cfg: ExperimentConfig, dataset) -> None:
    """`dataset.json` beside config.yaml: what the run's MLflow dataset input shows."""
    from platform.dashboard import DATASET_FILE, describe_dataset
    from platform.files import atomic_write_text

    source = str(getattr(dataset, "split_dir", "") or getattr(getattr(dataset, "cfg", None), "path", "")
                 or cfg.data.benchmark)
    name = f"{cfg.data.benchmark}:{Path(source).parent.name}/{Path(source).name}"
    try:
        description = describe_dataset(dataset, name, source)
        if getattr(dataset, "normalization", None):  # the policy's modes and whose statistics (LeRobot)
            description["normalization"] = dataset.normalization
        text = json.dumps(description, indent=1)
    except Exception as err:  # noqa: BLE001 - a reader without these attributes still trains
        print(f"[train] {run_dir / DATASET_FILE} not written ({type(err).__name__}: {err})", flush=True)
        return
    atomic_write_text(run_dir / DATASET_FILE, text)


def run_experiment(
    cfg: ExperimentConfig,
    run_dir: Path,
    resume: bool = False,
    evaluate: bool = True,
    on_metrics: MetricsFn | None = None,
) -> dict:
    """Dataset (collected if needed) -> training -> evaluation; returns the eval metrics."""
    benchmarks.prepare(cfg)
    ckpt = train(cfg, run_dir, resume=resume, on_metrics=on_metrics)
    result: dict = {"checkpoint": str(ckpt)}
    if evaluate:
        from platform.evaluate import evaluate_checkpoint

        metrics = evaluate_checkpoint(ckpt, cfg, video_dir=run_dir / "videos")
        result["metrics"] = metrics
        (run_dir / "eval.json").write_text(json.dumps(metrics, indent=1))
    return result


def main(argv: list[str] | None = None) -> int:
    """CLI entry point."""
    parser = argparse.ArgumentParser(prog="python -m platform.train", description=__doc__)
    parser.add_argument("config", help="configs/<x>.yaml")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--resume", action="store_true", help="continue from the last checkpoint")
    parser.add_argument("--run-dir", default=None, help="default: runs/<name>/seed<k>")
    parser.add_argument("--no-eval", action="store_true", help="skip the final evaluation")
    add_cluster_args(parser, "collection and evaluation actors")
    args = parser.parse_args(argv)
    cfg = cli_config(args.config, args.overrides + apply_cluster_args(args))
    run_dir = Path(args.run_dir) if args.run_dir else default_run_dir(cfg)

    from platform.config import ConfigError
    from platform.data.errors import DatasetError
    from platform.locks import DirLockedError, exclusive_dir
    from platform.tracking import TrackingUnavailable

    try:
        # held before the tracking run exists: a second process must not touch mlflow_run_id
        with exclusive_dir(run_dir, "train", resume=args.resume):
            return _tracked_main(cfg, run_dir, args)
    except (ConfigError, DatasetError, DirLockedError, TrackingUnavailable, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except OSError as err:
        if err.errno != errno.ENOSPC:
            raise
        from platform.checkpoint import no_space_error

        print(f"error: {no_space_error(err, run_dir)}", file=sys.stderr)  # the state on disk is intact
        return NO_SPACE_EXIT
    except Exception as err:
        # checked through sys.modules: importing them here (torch, lightning) would delay
        # the one-line report of a missing tracking server by seconds
        for module, name, code in (("platform.checkpoint", "CheckpointError", 2),
                                   ("platform.module", "NonFiniteError", 1)):
            if module in sys.modules and isinstance(err, getattr(sys.modules[module], name)):
                print(f"error: {err}", file=sys.stderr)
                return code
        raise


def _tracked_main(cfg: ExperimentConfig, run_dir: Path, args: argparse.Namespace) -> int:
    """`main` inside the run-dir lock: one MLflow run, its metrics through RunTracking."""
    from platform.dashboard import system_metrics
    from platform.tracking import log_run_record, numeric, resume_or_start_run, tracker_for
    from platform.tracking_buffer import RunTracking

    tracker = tracker_for(cfg)  # TrackingUnavailable within tracking.connect_timeout_s
    name = f"{cfg.name}-seed{cfg.seed}"
    run_id, new = resume_or_start_run(tracker, run_dir / "mlflow_run_id", name,
                                      tags={"kind": "train"}, resume=args.resume)
    if new:
        log_run_record(tracker, run_id, dump_yaml(cfg))
    tc = cfg.tracking
    tracking = RunTracking(tracker, run_id, run_dir, tc.retry_s, tc.flush_timeout_s, name, {"kind": "train"})
    try:
        with system_metrics(tracker.uri, run_id):
            result = run_experiment(cfg, run_dir, resume=args.resume, evaluate=not args.no_eval,
                                    on_metrics=tracking.log_metrics)
        tracking.log_dataset_file(run_dir)  # owed like the checkpoint: an outage now loses nothing
        if "metrics" in result:
            tracking.log_metrics(numeric(result["metrics"]), cfg.train.max_steps)
        tracking.log_checkpoint(result["checkpoint"])
        if (run_dir / "videos").is_dir():
            tracking.log_artifact(run_dir / "videos", "videos")  # the rollout videos
    except BaseException:
        try:
            tracking.finish("FAILED")  # bounded by flush_timeout_s, never by the server
        except OSError as err:  # a full disk refuses the journal's state too: report the first error
            print(f"[tracking] the journal's state was not saved ({err})", file=sys.stderr, flush=True)
        raise
    synced = tracking.finish("FINISHED")
    print(json.dumps(result.get("metrics", {}), indent=1))
    print(f"checkpoint: {result['checkpoint']}\nmlflow run: {run_id} ({tracker.uri})"
          + ("" if synced else f" -- not synced; python -m platform.replay {run_dir}"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
