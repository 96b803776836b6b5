"""The checkpoint contract: one directory that alone rebuilds the policy, written atomically.

Layout of `<run>/checkpoints/step_0000500/`:
  policy.pt        EMA weights (what evaluation uses) and the raw weights
  config.yaml      the resolved ExperimentConfig
  stats.json       dataset normalisation statistics (also inside the policy's buffers)
  trainer.ckpt     full Lightning state (optimiser, scheduler, EMA, step) for `--resume`
`<run>/checkpoints/LATEST` names the newest complete step directory.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import torch

from platform.files import atomic_write_text

LATEST = "LATEST"


def step_dir_name(step: int) -> str:
    """`step_0000500`."""
    return f"step_{step:07d}"


def write_checkpoint(
    ckpt_root: Path,
    step: int,
    weights: dict[str, Any],
    config_yaml: str,
    stats: dict,
    trainer_save=None,
    keep: int = 2,
) -> Path:
    """Write `ckpt_root/step_N` atomically (temp dir + rename), update LATEST, prune old ones.

    `trainer_save(path)` writes the Lightning trainer state, if resuming should be possible.
    """
    ckpt_root.mkdir(parents=True, exist_ok=True)
    final = ckpt_root / step_dir_name(step)
    tmp = Path(tempfile.mkdtemp(dir=ckpt_root, prefix=f".tmp_{final.name}_"))
    try:
        torch.save(weights, tmp / "policy.pt")
        (tmp / "config.yaml").write_text(config_yaml)
        (tmp / "stats.json").write_text(json.dumps(stats, indent=1))
        if trainer_save is not None:
            trainer_save(tmp / "trainer.ckpt")
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    atomic_write_text(ckpt_root / LATEST, final.name + "\n")
    steps = sorted(p for p in ckpt_root.glob("step_*") if p.is_dir())
    for old in steps[:-keep] if keep > 0 else []:
        if old != final:
            shutil.rmtree(old, ignore_errors=True)
    return final


def step_of(ckpt: Path) -> int:
    """The global step a checkpoint directory was written at (from its `step_N` name)."""
    return int(ckpt.name.split("_")[-1])


def latest_checkpoint(ckpt_root: Path) -> Path | None:
    """The newest complete checkpoint directory under `ckpt_root`, if any."""
    marker = ckpt_root / LATEST
    if not marker.is_file():
        return None
    path = ckpt_root / marker.read_text().strip()
    return path if (path / "policy.pt").is_file() else None


def resolve_checkpoint_dir(path: str | Path) -> Path:
    """Accept a step dir, a `checkpoints/` dir or a run dir; return the step dir."""
    path = Path(path)
    if (path / "policy.pt").is_file():
        return path
    for root in (path, path / "checkpoints"):
        found = latest_checkpoint(root)
        if found is not None:
            return found
    raise FileNotFoundError(
        f"{path}: no checkpoint here (expected policy.pt, or a checkpoints/LATEST marker)"
    )


def load_policy(path: str | Path, use_ema: bool = True):
    """Rebuild a policy from a checkpoint directory alone; returns (policy, ExperimentConfig)."""
    from models.registry import build_policy
    from platform.config import from_resolved_dict, read_yaml

    ckpt = resolve_checkpoint_dir(path)
    cfg = from_resolved_dict(read_yaml(ckpt / "config.yaml"), source=str(ckpt / "config.yaml"))
    policy = build_policy(cfg.policy, cfg.model)
    weights = torch.load(ckpt / "policy.pt", map_location="cpu", weights_only=True)
    key = "ema" if use_ema and weights.get("ema") is not None else "weights"
    policy.load_state_dict(weights[key])
    policy.eval()
    return policy, cfg
