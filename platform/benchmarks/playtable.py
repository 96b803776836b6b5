"""The built-in play table: play data collected here in CALVIN's format, CALVIN chains on it.

The dataset is content-addressed by the env and collection config (`dataset_dir`), collected
on first use by parallel Ray tasks (one pybullet env each, disjoint frame-id ranges of one
split) and only appears under its final name once complete, so an interrupted collection is
simply redone; concurrent runs of one config wait for the first to collect it.
"""

from __future__ import annotations

import dataclasses
import fcntl
import hashlib
import json
import shutil
import time
from pathlib import Path

from platform.benchmarks.base import Benchmark, with_model_window
from platform.benchmarks.calvin_chains import (
    chain_metrics,
    chain_report,
    chain_units,
    eval_chains,
    evaluate_chains,
    sequence_mode,
)
from platform.config import ConfigError, ExperimentConfig, to_dict
from platform.eval.scheduler import ActFn
from platform.paths import resolve_path

DONE = "COLLECTED.json"
# Bumped whenever the 34-task table's scene or expert changes what it collects, so that stale
# datasets are not reused (2: button and LED moved, slow push ends). The 8-task table's data
# stayed bit-identical through those changes (800 frames compared against the previous
# commit), so its key keeps its old form and existing datasets stay valid.
PLAYTABLE_34_LAYOUT = 2


def dataset_dir(cfg: ExperimentConfig) -> Path:
    """Where the play-table dataset for this env + collection config lives (content-addressed)."""
    key_fields = {"env": to_dict(cfg.env), "collect": to_dict(cfg.data.collect)}
    if cfg.env.task_set == "all":
        key_fields["layout"] = PLAYTABLE_34_LAYOUT
    key = json.dumps(key_fields, sort_keys=True)
    digest = hashlib.sha1(key.encode()).hexdigest()[:10]
    return resolve_path(cfg.data.root) / f"playtable_{digest}"


def finalize(cfg: ExperimentConfig) -> ExperimentConfig:
    """The CALVIN reader reads the collected split, with the model's chunk and foresight."""
    calvin = with_model_window(dataclasses.replace(cfg.data.calvin, path=str(dataset_dir(cfg))), cfg)
    return dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, calvin=calvin))


def dataset(cfg: ExperimentConfig):
    """The collected split, read by the CALVIN reader."""
    from platform.data.calvin import CalvinDataset

    return CalvinDataset(cfg.data.calvin)


def ensure_dataset(cfg: ExperimentConfig, parallel: bool = True) -> Path:
    """Make sure the play-table dataset `cfg` trains on exists; collect it if missing."""
    root = Path(cfg.data.calvin.path)
    if (root / DONE).is_file():
        return root
    root.parent.mkdir(parents=True, exist_ok=True)
    # concurrent trainings of the same config serialise here: one collects, the others wait and
    # reuse it (without the lock a second process would delete the first one's .partial files)
    with open(root.parent / f".{root.name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        if (root / DONE).is_file():
            return root
        return _collect_dataset(cfg, root, parallel)


def _embed_text_fn(cfg: ExperimentConfig):
    """The offline text encoder's embeddings for `auto_lang_ann.npy` (`language.emb`)."""
    from models.encoders.text import HashedTextEncoder

    enc = cfg.model.encoder
    encoder = HashedTextEncoder(dim=enc.lang_dim, n_buckets=enc.lang_buckets)
    return lambda texts: encoder(list(texts)).numpy()


def _collect_split(split_dir: Path, cfg: ExperimentConfig, n_frames: int, seed: int, parallel: bool) -> dict:
    from platform.envs.playtable.collector import collect_part, finalize_split, part_ranges

    coll = cfg.data.collect
    args = [(split_dir, cfg.env, seed * 1000 + i, n, start,
             coll.tasks_per_episode, coll.home_prob, coll.action_noise)
            for i, (start, n) in enumerate(part_ranges(n_frames, coll.parts))]
    t0 = time.time()
    if parallel and len(args) > 1:
        import ray

        from platform.cluster import init_ray

        init_ray()
        task = ray.remote(num_cpus=1, max_retries=2)(collect_part)
        parts = ray.get([task.remote(*a) for a in args])
    else:
        parts = [collect_part(*a) for a in args]
    stats = finalize_split(split_dir, parts, lang_fraction=coll.lang_fraction, seed=seed,
                           embed_text=_embed_text_fn(cfg))
    stats = dict(stats)
    stats["wall_s"] = time.time() - t0
    stats["frames_per_s_total"] = n_frames / max(stats["wall_s"], 1e-9)
    return stats


def _collect_dataset(cfg: ExperimentConfig, root: Path, parallel: bool) -> Path:
    """Collect the play-table dataset into `<root>.partial`, then rename it to `root`."""
    tmp = root.with_name(root.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    coll = cfg.data.collect
    print(f"[collect] play-table dataset -> {root} ({coll.frames_train} training frames, "
          f"{coll.parts} parts)", flush=True)
    report = {"config": {"env": to_dict(cfg.env), "collect": to_dict(coll)}}
    report["training"] = _collect_split(tmp / "training", cfg, coll.frames_train, coll.seed, parallel)
    if coll.frames_val > 0:
        report["validation"] = _collect_split(
            tmp / "validation", cfg, coll.frames_val, coll.seed + 7919, parallel
        )
    (tmp / DONE).write_text(json.dumps(report, indent=1, default=str))
    tmp.rename(root)
    tr = report["training"]
    print(f"[collect] done: {tr.get('frames', coll.frames_train)} frames in {tr['wall_s']:.0f}s "
          f"({tr['frames_per_s_total']:.1f} frames/s overall)", flush=True)
    return root


def instructions(cfg: ExperimentConfig) -> dict[str, str]:
    """task -> sentence: the held-out sentence per task (`eval.instructions: val`) or the first
    training one (`train`)."""
    from platform.envs.playtable.language import TRAIN_INSTRUCTIONS, VAL_INSTRUCTIONS

    if cfg.eval.instructions == "val":
        return dict(VAL_INSTRUCTIONS)
    return {t: s[0] for t, s in TRAIN_INSTRUCTIONS.items()}


def evaluate(act_fn: ActFn, chunk_shape: tuple[int, int], cfg: ExperimentConfig, use_ray: bool) -> dict:
    """CALVIN chains on the play table (its own generator by default, or CALVIN's official)."""
    from platform.envs.playtable import tasks as T
    from platform.eval.workers import PlayTableFactory

    seqs = sequence_mode(cfg, "playtable")
    chains = eval_chains(cfg, seqs)
    task_set = cfg.env.task_set
    missing = sorted({t for c in chains for t in c.tasks} - set(T.task_set(task_set)))
    if missing:
        raise ConfigError(f"eval.sequences {seqs!r}: env.task_set {task_set!r} of the play table "
                          f"lacks task(s) {missing}; use env.task_set=all or "
                          f"eval.sequences=playtable")
    return evaluate_chains(act_fn, chunk_shape, cfg, use_ray, chains, PlayTableFactory(cfg.env),
                           instructions(cfg), seqs, "playtable")


BENCHMARK = Benchmark(
    name="playtable",
    summary="built-in pybullet play table modelled on CALVIN: play data collected here, CALVIN chains",
    dataset=dataset,
    prepare=ensure_dataset,
    finalize=finalize,
    evaluate=evaluate,
    metrics=chain_metrics,
    report=chain_report,
    units=chain_units,
)
