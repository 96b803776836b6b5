"""The checkpoint contract: one directory that alone rebuilds the policy, written atomically.

Layout of `<run>/checkpoints/step_0000500/`:
  policy.pt        EMA weights (what evaluation uses), the raw weights and the policy's name
  config.yaml      the resolved ExperimentConfig
  stats.json       dataset normalisation statistics (also inside the policy's buffers)
  trainer.ckpt     full Lightning state (optimiser, scheduler, EMA, step) for `--resume`
`<run>/checkpoints/LATEST` names the newest complete step directory.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import uuid
from pathlib import Path
from typing import Any

import torch

from platform.files import atomic_write_text

LATEST = "LATEST"
TMP_PREFIX = ".tmp_"  # .tmp_step_0000500_<pid>_<random>: a write in progress (or interrupted)


class CheckpointError(ValueError):
    """A checkpoint that cannot be used as asked (names the file, the key, what was expected)."""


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
    remove_stale_temp_dirs(ckpt_root)
    final = ckpt_root / step_dir_name(step)
    # mkdir (not mkdtemp, which makes it 0700): the step dir gets the umask's permissions
    tmp = ckpt_root / f"{TMP_PREFIX}{final.name}_{os.getpid()}_{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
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


def remove_stale_temp_dirs(ckpt_root: Path) -> list[Path]:
    """Delete the temp dirs of checkpoint writes whose process is gone (killed mid-write);
    returns them. A live writer's dir (another PID still running) is left alone."""
    removed = []
    for tmp in ckpt_root.glob(f"{TMP_PREFIX}step_*"):
        m = re.fullmatch(r"\.tmp_step_\d+_(\d+)_[0-9a-f]{8}", tmp.name)
        if m and int(m.group(1)) != os.getpid():  # an older name (no PID) is always stale
            try:
                os.kill(int(m.group(1)), 0)  # raises if no such process
                continue  # a live writer (the run-dir lock normally rules this out)
            except ProcessLookupError:
                pass
            except PermissionError:  # another user's live process
                continue
        shutil.rmtree(tmp, ignore_errors=True)
        removed.append(tmp)
    return removed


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
    """Accept a step dir, a `checkpoints/` dir, a run dir or a registered model
    (`models:/<name>@champion`, fetched from the Model Registry); return the step dir."""
    if str(path).startswith("models:/"):
        return registered_checkpoint(str(path))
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


def registered_checkpoint(uri: str) -> Path:
    """A Model Registry checkpoint, downloaded into `runs/registry/` (the tracking store from
    MLFLOW_TRACKING_URI, else the project's local store)."""
    from platform.dashboard import download_model
    from platform.paths import PROJECT_ROOT
    from platform.tracking import local_store_uri

    tracking_uri = os.environ.get("MLFLOW_TRACKING_URI") or local_store_uri()
    return download_model(uri, tracking_uri, PROJECT_ROOT / "runs" / "registry")


def load_weights(ckpt: Path) -> dict[str, Any]:
    """`policy.pt` of a step dir: {"ema", "weights"}; CheckpointError when it is unreadable."""
    path = Path(ckpt) / "policy.pt"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: checkpoint weights not found")
    try:
        saved = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises RuntimeError, EOFError, UnpicklingError, ...
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise CheckpointError(f"{path}: not a readable checkpoint ({type(err).__name__}: {first}); "
                              "expected the torch file write_checkpoint saves (truncated copy?)") from err
    if not isinstance(saved, dict) or not isinstance(saved.get("weights"), dict):
        raise CheckpointError(f"{path}: missing key 'weights' (has {sorted(saved) if isinstance(saved, dict) else type(saved).__name__}); "
                              "expected {'ema': state_dict, 'weights': state_dict}")
    return saved


def fit_state_dict(policy: torch.nn.Module, state: dict[str, Any], source: str, what: str) -> None:
    """Load `state` into `policy` strictly; CheckpointError saying whose weights they are not."""
    own = policy.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    shapes = [f"{k} {tuple(state[k].shape)} vs {tuple(own[k].shape)}"
              for k in own if k in state and own[k].shape != state[k].shape]
    if missing or unexpected or shapes:
        kind = ("weights of another policy or architecture" if missing or unexpected
                else "weights of another size of this policy")
        raise CheckpointError(
            f"{source}: {kind}: they do not fit {what} ({len(missing)} missing keys, e.g. "
            f"{missing[:3]}; {len(unexpected)} unexpected keys, e.g. {unexpected[:3]}; "
            f"{len(shapes)} shape mismatches, e.g. {shapes[:2]})")
    policy.load_state_dict(state)


def load_policy(path: str | Path, use_ema: bool = True):
    """Rebuild a policy from a checkpoint directory alone; returns (policy, ExperimentConfig)."""
    from models.registry import build_policy
    from platform.config import from_resolved_dict, read_yaml

    ckpt = resolve_checkpoint_dir(path)
    cfg = from_resolved_dict(read_yaml(ckpt / "config.yaml"), source=str(ckpt / "config.yaml"))
    policy = build_policy(cfg.policy, cfg.model)
    weights = load_weights(ckpt)
    if weights.get("policy", cfg.policy) != cfg.policy:  # written since the key exists
        raise CheckpointError(f"{ckpt / 'policy.pt'}: key 'policy' says these are weights of policy "
                              f"{weights['policy']!r}, but {ckpt / 'config.yaml'} says {cfg.policy!r}")
    key = "ema" if use_ema and weights.get("ema") is not None else "weights"
    fit_state_dict(policy, weights[key], f"{ckpt / 'policy.pt'} (key {key!r})",
                   f"policy {cfg.policy!r} (preset {cfg.model_preset!r}) of {ckpt / 'config.yaml'}")
    policy.eval()
    return policy, cfg


def checkpoint_layers(ckpt: Path, overrides: list[str]) -> list:
    """The config layers of a trained checkpoint plus `--set` overrides; a `policy` or
    `model_preset` override is a ConfigError saying so (the saved model section would
    otherwise be read against the other policy's schema and blame one of its keys)."""
    from platform.config import ConfigError, config_layers, parse_overrides, read_yaml

    saved = read_yaml(ckpt / "config.yaml")
    for key, value in parse_overrides(overrides):
        if key in ("policy", "model_preset") and value != saved.get(key):
            raise ConfigError(
                f"--set {key}={value}: {ckpt / 'config.yaml'} was trained as {key} "
                f"{saved.get(key)!r}; a trained checkpoint's {key} cannot change (train a new run "
                f"with --set {key}={value} instead)")
    return config_layers(ckpt / "config.yaml", overrides)
