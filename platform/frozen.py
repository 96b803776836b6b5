"""Frozen-encoder caches of a training run: built once per dataset, then read with every batch.

The policy names its cacheable frozen encoders (`Policy.frozen_embedders`: MDT's CLIP goal
encoder, MDT-V's token encoder per camera); the data layer stores their outputs for every frame
beside the dataset's memory-mapped cache (platform/data/frozen_cache.py) and the sampler's
batches then carry them, so training never runs those encoders (docs/reference_impl.md, "Frozen
CLIP cost per step"). This module joins the two: it may import `models/` and `platform/data/`,
which may not import each other.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from platform.data.frozen_cache import (
    EmbeddedDataset,
    EmbeddingTable,
    build_embedding_cache,
    embedding_root,
    frame_source,
    source_fingerprint,
)


def _numpy_embed(embed: Callable[[torch.Tensor], torch.Tensor]) -> Callable[[np.ndarray], np.ndarray]:
    """A torch embed function as the data layer's numpy one (uint8 in, float32 out)."""

    def run(images: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return embed(torch.from_numpy(images)).float().cpu().numpy()

    return run


def build_frozen_caches(policy, reader, batch_size: int = 16, progress: bool = True,
                        log: Callable[[str], None] = print) -> tuple[EmbeddingTable | None, dict[str, EmbeddingTable]]:
    """The goal table and the per-camera observation tables of `policy`'s frozen embedders over
    every frame of `reader` (built or reused); (None, {}) when there is nothing to cache."""
    embedders = policy.frozen_embedders()
    if not embedders:
        return None, {}
    try:
        ids, read = frame_source(reader)
    except TypeError as err:
        log(f"[frozen] {err}; frozen encoders run at every step")
        return None, {}
    root = embedding_root(reader)
    was_training = policy.training
    policy.eval()  # the cached outputs are evaluation's view: no augmentation
    goal, obs = None, {}
    try:
        for e in embedders:
            fp = {"source": source_fingerprint(reader, e.camera, ids), "encoder": e.fingerprint}
            table = build_embedding_cache(root, e.camera, fp, ids, read, _numpy_embed(e.embed),
                                          batch_size=batch_size, progress=progress)
            log(f"[frozen] {e.camera} -> {', '.join(e.uses)}: {table.cache_dir} "
                f"({table.disk_bytes() / 2**20:.1f} MiB, {len(ids)} frames)")
            if "goal" in e.uses:
                goal = table
            if "obs" in e.uses:
                obs[e.camera] = table
    finally:
        policy.train(was_training)
    return goal, obs


def attach_frozen_caches(policy, sampler, device: str | torch.device = "cpu", batch_size: int | None = None,
                         log: Callable[[str], None] = print) -> list[str]:
    """Give `sampler` (a PlayBatchSampler) batches that carry the policy's cached frozen-encoder
    outputs; the caches are built on `device` (then the policy goes back where it was).
    Returns what is cached ("goal", "rgb_static", "rgb_gripper")."""
    home = next(policy.buffers()).device
    device = torch.device(device)
    policy.to(device)
    try:
        bs = batch_size or (128 if device.type == "cuda" else 16)
        goal, obs = build_frozen_caches(policy, sampler.dataset, batch_size=bs, log=log)
    finally:
        policy.to(home)
    if goal is None and not obs:
        return []
    sampler.dataset = EmbeddedDataset(sampler.dataset, goal, obs)
    return (["goal"] if goal is not None else []) + sorted(obs)


__all__ = ["build_frozen_caches", "attach_frozen_caches"]
