"""The checkpoint contract: one directory that alone rebuilds the policy, written atomically.

Layout of `<run>/checkpoints/step_0000500/`:
  policy.pt        EMA weights (what evaluation uses), the raw weights and the policy's name
  config.yaml      the resolved ExperimentConfig
  stats.json       dataset normalisation statistics (also inside the policy's buffers)
  trainer.ckpt     full Lightning state (optimiser, scheduler, EMA, step) for `--resume`
  manifest.json    the size and sha256 of every other file, recorded before the rename
`<run>/checkpoints/LATEST` names the newest step directory written. A checkpoint is complete
only when every file matches its manifest (one written before manifests existed: when every
file loads); `latest_checkpoint` falls back to the newest complete one, saying why, and pruning
never removes it.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import re
import shutil
import sys
import uuid
import zipfile
from pathlib import Path
from typing import Any

import torch

from platform.files import atomic_write_text

LATEST = "LATEST"
TMP_PREFIX = ".tmp_"  # .tmp_step_0000500_<pid>_<random>: a write in progress (or interrupted)


class CheckpointError(ValueError):
    """A checkpoint that cannot be used as asked (names the file, the key, what was expected)."""


MANIFEST = "manifest.json"


class NoSpaceError(OSError):
    """A write that ran out of disk space: one line naming the directory, the space it needs
    (about) and the space free."""

    def __init__(self, directory: Path, needed_bytes: int | None) -> None:
        """Measure the free space of `directory` now (after the failed write was cleaned up)."""
        free = shutil.disk_usage(_existing(directory)).free
        needs = f"needs about {_mb(needed_bytes)} MB, " if needed_bytes else ""
        super().__init__(errno.ENOSPC, f"{directory}: no space left on device ({needs}{_mb(free)} MB free)")
        self.directory, self.needed_bytes, self.free_bytes = Path(directory), needed_bytes, free

    def __str__(self) -> str:
        return self.strerror


def _mb(n: int | None) -> str:
    return f"{(n or 0) / 2**20:.1f}"


def _existing(path: Path) -> Path:
    path = Path(path)
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def no_space_error(err: OSError, fallback_dir: Path) -> NoSpaceError:
    """An ENOSPC OSError as a NoSpaceError (its file's directory, else `fallback_dir`)."""
    if isinstance(err, NoSpaceError):
        return err
    return NoSpaceError(Path(err.filename).parent if err.filename else Path(fallback_dir), None)


def _out_of_space(err: BaseException) -> bool:
    """Whether ENOSPC is `err` or behind it (torch.save reports it as a RuntimeError whose
    context, when it wrote through a Python file, is the OSError)."""
    seen = set()
    while err is not None and id(err) not in seen:
        seen.add(id(err))
        if isinstance(err, OSError) and err.errno == errno.ENOSPC:
            return True
        err = err.__cause__ or err.__context__
    return False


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
    try:
        tmp.mkdir()
        torch.save(weights, tmp / "policy.pt")
        (tmp / "config.yaml").write_text(config_yaml)
        (tmp / "stats.json").write_text(json.dumps(stats, indent=1))
        if trainer_save is not None:
            trainer_save(tmp / "trainer.ckpt")
        write_manifest(tmp)  # last: a checkpoint whose files all match it is complete
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
        atomic_write_text(ckpt_root / LATEST, final.name + "\n")
    except Exception as err:
        shutil.rmtree(tmp, ignore_errors=True)
        needed = _expected_size(ckpt_root, weights)
        # torch.save reports a full disk as a RuntimeError without errno: judge by what is free
        if _out_of_space(err) or shutil.disk_usage(ckpt_root).free < needed:
            raise NoSpaceError(ckpt_root, needed) from err
        raise
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    prune(ckpt_root, keep, final)
    return final


def prune(ckpt_root: Path, keep: int, final: Path) -> list[Path]:
    """Keep `final` and the newest complete checkpoints up to `keep` in all (0: keep all);
    remove the rest, incomplete ones included (never the newest complete one). Returns them."""
    if keep <= 0:
        return []
    removed, kept = [], 0
    for old in sorted((p for p in ckpt_root.glob("step_*") if p.is_dir()), key=step_of, reverse=True):
        if old == final or (kept < keep and checkpoint_problem(old) is None):
            kept += 1
            continue
        shutil.rmtree(old, ignore_errors=True)
        removed.append(old)
    return removed


def _expected_size(ckpt_root: Path, weights: dict[str, Any]) -> int:
    """About how many bytes a checkpoint takes: the newest one's size, else three times the
    weights' tensors (policy.pt holds EMA and raw weights; trainer.ckpt adds the optimiser)."""
    for old in sorted((p for p in ckpt_root.glob("step_*") if p.is_dir()), key=step_of, reverse=True):
        return sum(f.stat().st_size for f in old.iterdir() if f.is_file())
    tensors = [t for part in weights.values() if isinstance(part, dict)
               for t in part.values() if isinstance(t, torch.Tensor)]
    return 3 * sum(t.numel() * t.element_size() for t in tensors)


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def write_manifest(folder: Path) -> None:
    """`manifest.json`: the size and sha256 of every other file in `folder`."""
    files = {p.name: {"size": p.stat().st_size, "sha256": _sha256(p)}
             for p in sorted(Path(folder).iterdir()) if p.is_file() and p.name != MANIFEST}
    (Path(folder) / MANIFEST).write_text(json.dumps({"files": files}, indent=1))


def checkpoint_problem(ckpt: Path, names: tuple[str, ...] | None = None) -> str | None:
    """Why `ckpt` is not complete ('<file>: what is wrong'), or None when it is: every file
    (or those of `names`) matches `manifest.json`; without a manifest (an older version),
    `policy.pt` and every file present must load."""
    ckpt = Path(ckpt)
    manifest = ckpt / MANIFEST
    if not manifest.is_file():
        return _legacy_problem(ckpt, names)
    try:
        files = json.loads(manifest.read_text())["files"]
        recorded = {name: (int(e["size"]), str(e["sha256"])) for name, e in files.items()}
    except (OSError, ValueError, KeyError, TypeError) as err:
        return f"{manifest}: unreadable manifest ({type(err).__name__}: {err})"
    for name in names or tuple(recorded):
        path = ckpt / name
        if name not in recorded:
            return f"{path}: not recorded in {manifest}"
        size, sha = recorded[name]
        if not path.is_file():
            return f"{path}: missing (recorded in {manifest})"
        if path.stat().st_size != size:
            return (f"{path}: {path.stat().st_size} bytes, but {manifest} recorded {size} "
                    "(truncated or changed after it was written)")
        if _sha256(path) != sha:
            return f"{path}: its sha256 differs from the one {manifest} recorded (corrupted)"
    return None


def _legacy_problem(ckpt: Path, names: tuple[str, ...] | None) -> str | None:
    """checkpoint_problem of a checkpoint without a manifest: each file loads."""
    import yaml

    present = tuple(p.name for p in sorted(ckpt.iterdir()) if p.is_file()) if ckpt.is_dir() else ()
    for name in names or dict.fromkeys(("policy.pt", *present)):
        path = ckpt / name
        if not path.is_file():
            return f"{path}: missing"
        try:
            if path.suffix in (".pt", ".ckpt"):  # torch's zip format: testzip checks every CRC
                with zipfile.ZipFile(path) as z:
                    bad = z.testzip()
                if bad is not None:
                    return f"{path}: member {bad} is corrupted"
            elif path.suffix == ".json":
                json.loads(path.read_text())
            elif path.suffix == ".yaml":
                yaml.safe_load(path.read_text())
        except (OSError, ValueError, zipfile.BadZipFile, yaml.YAMLError) as err:
            return f"{path}: does not load ({type(err).__name__}: {str(err)[:200]}; truncated?)"
    return None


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
    """The newest complete checkpoint directory under `ckpt_root` (LATEST's, else the newest
    older complete one, with a warning naming the bad file); None when there is none yet;
    CheckpointError when there are checkpoints but none is complete."""
    marker = Path(ckpt_root) / LATEST
    if not marker.is_file():
        return None
    named = marker.parent / marker.read_text().strip()
    top = step_of(named) if named.name.startswith("step_") else float("inf")
    candidates = sorted((p for p in marker.parent.glob("step_*") if p.is_dir() and step_of(p) <= top),
                        key=step_of, reverse=True)
    problems = []
    for ckpt in candidates:
        problem = checkpoint_problem(ckpt)
        if problem is None:
            for bad in problems:
                print(f"[checkpoint] warning: {bad}; using the newest complete checkpoint {ckpt}",
                      file=sys.stderr, flush=True)
            return ckpt
        problems.append(problem)
    if problems:
        raise CheckpointError(f"{marker.parent}: no complete checkpoint ({'; '.join(problems)})")
    return None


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


def verify_files(ckpt: Path, names: tuple[str, ...]) -> None:
    """CheckpointError naming the first of `names` in `ckpt` that is not what was written
    (checkpoint_problem): a flipped byte loads without an error, but not past its sha256."""
    problem = checkpoint_problem(Path(ckpt), names)
    if problem:
        raise CheckpointError(f"{problem}; expected the file write_checkpoint saved")


def load_weights(ckpt: Path, verify: bool = True) -> dict[str, Any]:
    """`policy.pt` of a step dir: {"ema", "weights"}; CheckpointError when it is unreadable or
    (`verify`) not the file that was written (`load_policy` verifies after its own checks)."""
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
    if verify:
        verify_files(Path(ckpt), ("policy.pt",))
    return saved


def fit_state_dict(policy: torch.nn.Module, state: dict[str, Any], source: str, what: str) -> None:
    """Load `state` into `policy` strictly; CheckpointError saying whose weights they are not.
    Buffers a policy declares as defaulted (DEFAULTED_BUFFERS: newer than the checkpoint, with
    initial values that act as it did) keep their initial values when `state` lacks them."""
    own = policy.state_dict()
    defaulted = tuple(getattr(policy, "DEFAULTED_BUFFERS", ()))
    fill = {k: v for k, v in own.items() if k not in state and k.rsplit(".", 1)[-1] in defaulted}
    state = {**state, **fill}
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
    weights = load_weights(ckpt, verify=False)  # weights of another policy: say that first
    if weights.get("policy", cfg.policy) != cfg.policy:  # written since the key exists
        raise CheckpointError(f"{ckpt / 'policy.pt'}: key 'policy' says these are weights of policy "
                              f"{weights['policy']!r}, but {ckpt / 'config.yaml'} says {cfg.policy!r}")
    key = "ema" if use_ema and weights.get("ema") is not None else "weights"
    fit_state_dict(policy, weights[key], f"{ckpt / 'policy.pt'} (key {key!r})",
                   f"policy {cfg.policy!r} (preset {cfg.model_preset!r}) of {ckpt / 'config.yaml'}")
    verify_files(ckpt, ("config.yaml", "policy.pt"))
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
