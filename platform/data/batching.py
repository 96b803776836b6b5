"""Step-indexed play batches: a "vis" batch of all play windows and a "lang" batch of labelled ones.

The batch of step s depends only on (seed, s) (`np.random.default_rng([seed, s])`), so a run
resumed at step s sees exactly the data it would have seen, whatever the worker count.

Data-parallel training (`train.num_workers` = N > 1): every rank draws the same global batch of
step s and keeps its slice, `shard_rows(batch, rank, N)`: rows [rank * B / N, (rank + 1) * B / N)
of the vis batch and of the lang batch alike, so the N ranks together hold exactly the windows
(and goals) of one process at batch B. B must divide by N (the config refuses anything else:
a remainder would weight the samples of a smaller slice more in the averaged gradient).
Each rank reads the whole global batch before slicing -- its goal offsets are drawn from the
step's generator over the whole batch, so a rank cannot draw its own part alone.
"""

from __future__ import annotations

import numpy as np

from .calvin import CalvinDataset


class PlayBatchSampler:
    """`batch(step) -> {"vis": stacked, "lang": stacked | None}` (see CalvinDataset.sample_batch).

    vis:  window starts uniform over all valid starts of all segments.
    lang: an annotation uniform over the annotations, then a start uniform in its start range.
    Holds no open files; the dataset's memory maps reopen lazily after unpickling, so the
    sampler can be shipped to DataLoader worker processes.
    """

    def __init__(self, dataset: CalvinDataset, batch_vis: int, batch_lang: int, seed: int):
        if batch_vis < 0 or batch_lang < 0:
            raise ValueError(
                f"batch sizes must be >= 0, got batch_vis={batch_vis}, batch_lang={batch_lang}"
            )
        if dataset.len_vis == 0 and batch_vis > 0:
            raise ValueError(f"{dataset!r} has no window of {dataset.cfg.action_chunk} frames")
        self.dataset = dataset
        self.batch_vis = int(batch_vis)
        self.batch_lang = int(batch_lang)
        self.seed = int(seed)

    def rng(self, step: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, int(step)])

    def batch(self, step: int) -> dict:
        rng = self.rng(step)
        ds = self.dataset
        vis_ids = ds.vis_start(rng.integers(0, ds.len_vis, size=self.batch_vis))
        vis = ds.sample_batch(vis_ids, rng)
        lang = None
        if ds.len_lang > 0 and self.batch_lang > 0:
            ann = rng.integers(0, ds.len_lang, size=self.batch_lang)
            lo, hi = ds.lang_start[ann], ds.lang_last_start[ann]
            starts = rng.integers(lo, hi + 1)  # inclusive start range of each annotation
            lang = ds.sample_batch(starts, rng, lang_indices=ann)
        return {"vis": vis, "lang": lang}


def shard_rows(stacked: dict | None, rank: int, world: int) -> dict | None:
    """Rank `rank`'s slice of a stacked batch (every array and list cut along its first axis):
    rows [rank * B / world, (rank + 1) * B / world). B must divide by `world`."""
    if stacked is None or world == 1:
        return stacked
    sizes = {len(v) for v in stacked.values()}
    if len(sizes) != 1:
        raise ValueError(f"a stacked batch has one size along its first axis, got {sorted(sizes)}")
    (total,) = sizes
    if total % world:
        raise ValueError(f"a batch of {total} rows cannot be split evenly over {world} workers")
    n = total // world
    return {k: v[rank * n:(rank + 1) * n] for k, v in stacked.items()}


def shard_batch(batch: dict, rank: int, world: int) -> dict:
    """`PlayBatchSampler.batch(step)` -> rank `rank`'s slice of its vis and lang batches."""
    return {"vis": shard_rows(batch["vis"], rank, world), "lang": shard_rows(batch.get("lang"), rank, world)}
