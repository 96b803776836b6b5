"""The Policy interface every model implements, and the batch types it consumes.

Shapes: B batch, T action chunk length, A action dim (7), H/W image size.
Images arrive as uint8 (B, H, W, 3); a policy converts and normalises them itself, and keeps
its normalisation statistics as buffers so that a checkpoint alone is enough to act.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field, fields, replace
from typing import Any

import torch
from torch import nn

from models.config import PolicyIOConfig


def _pinned(obj: Any) -> Any:
    """A copy of a batch dataclass (tensors, lists, None, nested batches) in page-locked memory."""
    out = {}
    for f in fields(obj):
        v = getattr(obj, f.name)
        out[f.name] = v.pin_memory() if isinstance(v, torch.Tensor) else (_pinned(v) if hasattr(v, "pin_memory") else v)
    return replace(obj, **out)


@dataclass
class Observation:
    """Current observation of B environments or samples."""

    rgb_static: torch.Tensor  # (B, H, W, 3) uint8
    rgb_gripper: torch.Tensor  # (B, h, w, 3) uint8
    robot_obs: torch.Tensor | None = None  # (B, 15) float32, raw (unnormalised)
    # a frozen encoder's outputs for these camera images, read from a per-frame cache (training
    # only; FrozenEmbedder): a policy then skips that encoder. (B, ...) float16 or float32
    frozen_static: torch.Tensor | None = None
    frozen_gripper: torch.Tensor | None = None

    def pin_memory(self) -> Observation:
        """Page-locked copy (DataLoader pin_memory=True calls this), for async copies to a GPU."""
        return _pinned(self)


@dataclass
class Goal:
    """A goal per sample: a language instruction or a goal image (exactly one is set)."""

    lang: list[str] | None = None  # B instructions
    rgb_static: torch.Tensor | None = None  # (B, H, W, 3) uint8 goal image

    def __post_init__(self) -> None:
        if (self.lang is None) == (self.rgb_static is None):
            raise ValueError("Goal needs exactly one of lang or rgb_static")


@dataclass
class TrainBatch:
    """Windows of play data, all with an image goal; `lang` is set for labelled windows."""

    obs: Observation
    actions: torch.Tensor  # (B, T, A) float32 in the dataset's units (the policy normalises)
    goal_rgb_static: torch.Tensor  # (B, H, W, 3) uint8
    future_rgb_static: torch.Tensor  # (B, H, W, 3) uint8, frame t+v for MGF
    future_rgb_gripper: torch.Tensor  # (B, h, w, 3) uint8
    lang: list[str] | None = None  # B instructions when every window is labelled
    # the frozen goal encoder's output for goal_rgb_static, from a per-frame cache (B, ...)
    goal_embedding: torch.Tensor | None = None

    def pin_memory(self) -> TrainBatch:
        """Page-locked copy (DataLoader pin_memory=True calls this), for async copies to a GPU."""
        return _pinned(self)


@dataclass
class FrozenEmbedder:
    """A frozen encoder whose outputs a dataset can compute once per frame and cache.

    `embed` maps uint8 camera images (n, H, W, 3) to (n, *shape) exactly as the policy encodes
    them in evaluation (no augmentation); `fingerprint` names the weights (a hash) and the image
    preprocessing, so a cache is rebuilt when either changes. `uses` says which batch fields the
    cache fills: "goal" (TrainBatch.goal_embedding, at goal frames) and/or "obs"
    (Observation.frozen_static or frozen_gripper, at the window's current frame).
    """

    camera: str  # "rgb_static" or "rgb_gripper"
    uses: tuple[str, ...]
    embed: Callable[[torch.Tensor], torch.Tensor]
    fingerprint: dict = field(default_factory=dict)


def weights_digest(module: nn.Module) -> str:
    """sha256 of a module's parameters and buffers (names, dtypes, shapes and bytes)."""
    import hashlib

    h = hashlib.sha256()
    tensors = list(module.named_parameters()) + list(module.named_buffers())
    for name, t in sorted(tensors, key=lambda kv: kv[0]):
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
        h.update(t.detach().to("cpu").contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


@dataclass
class PlayBatch:
    """One training step's data, as in the paper: labelled windows and all play windows."""

    vis: TrainBatch  # windows from all play data (image goals)
    lang: TrainBatch | None = None  # language-labelled windows (both goal kinds)

    def pin_memory(self) -> PlayBatch:
        """Page-locked copy (DataLoader pin_memory=True calls this), for async copies to a GPU."""
        return _pinned(self)

    def parts(self) -> list[TrainBatch]:
        """[vis] or [vis, lang]: the batches whose losses a training step averages."""
        if self.lang is not None and self.lang.lang is None:
            raise ValueError("PlayBatch.lang needs TrainBatch.lang instructions")
        return [self.vis] + ([self.lang] if self.lang is not None else [])


def cat_observations(observations: list[Observation]) -> Observation:
    """Concatenate observations along the batch, so that one encoder pass serves every part.

    Exact: the image encoders normalise per sample (GroupNorm), so no sample sees another.
    """
    if len(observations) == 1:
        return observations[0]
    def cat(name: str) -> torch.Tensor | None:
        parts = [getattr(o, name) for o in observations]
        return None if any(p is None for p in parts) else torch.cat(parts)

    return Observation(
        rgb_static=torch.cat([o.rgb_static for o in observations]),
        rgb_gripper=torch.cat([o.rgb_gripper for o in observations]),
        robot_obs=cat("robot_obs"), frozen_static=cat("frozen_static"), frozen_gripper=cat("frozen_gripper"),
    )


def part_means(per_sample: torch.Tensor, sizes: list[int]) -> torch.Tensor:
    """Per-sample losses (n,) of concatenated parts of `sizes` -> one mean per part (n_parts,)."""
    return torch.stack([s.mean() for s in per_sample.split(sizes)])


class Policy(nn.Module, ABC):
    """A goal-conditioned action-chunk policy."""

    @abstractmethod
    def compute_loss(self, batch: PlayBatch) -> tuple[torch.Tensor, dict[str, float]]:
        """Total training loss and a flat dict of named scalar parts."""

    @abstractmethod
    def predict_actions(
        self, obs: Observation, goal: Goal, noise: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Action chunks (B, T, A); `noise` (B, T, A) fixes a sampler's start for determinism."""

    def reset(self) -> None:
        """Forget per-episode state (caches of goal embeddings, counters)."""

    def frozen_embedders(self) -> list[FrozenEmbedder]:
        """The frozen encoders whose per-frame outputs training may read from a cache ([]: none)."""
        return []

    @abstractmethod
    def set_normalization(self, stats: dict) -> None:
        """Store dataset statistics (`robot_obs`, and `action` with its mode) as buffers."""


# LeRobot's names for how a vector feature is normalised (docs/lerobot.md, "Normalisation")
NORM_MODES = ("IDENTITY", "MEAN_STD", "MIN_MAX")


def norm_params(mode: str, entry: dict, dim: int, what: str) -> tuple[torch.Tensor, torch.Tensor]:
    """(loc, scale), each (dim,) float32, such that x_norm = (x - loc) / scale under `mode`:
    MEAN_STD (mean, std), MIN_MAX (to [-1, 1]: mid-range, half-range), IDENTITY (0, 1)."""
    if mode not in NORM_MODES:
        raise ValueError(f"{what} normalisation mode {mode!r}: must be one of {list(NORM_MODES)}")
    if mode == "IDENTITY":
        return torch.zeros(dim), torch.ones(dim)
    names = ("mean", "std") if mode == "MEAN_STD" else ("min", "max")
    missing = [n for n in names if n not in entry]
    if missing:
        raise ValueError(f"{what} statistics lack {missing} needed by {mode} (have {sorted(entry)})")
    a, b = (torch.as_tensor(entry[n], dtype=torch.float64).flatten() for n in names)
    if a.numel() != dim or b.numel() != dim:
        raise ValueError(f"{what} statistics have {a.numel()}/{b.numel()} entries, the policy takes {dim}")
    loc, spread = (a, b) if mode == "MEAN_STD" else ((a + b) / 2, (b - a) / 2)
    # a constant dimension (std == 0, min == max) would divide by zero: it is only centred,
    # so its normalised value is 0 and un-normalising gives the constant back
    scale = torch.where(spread > 1e-8, spread, torch.ones_like(spread))
    return loc.float(), scale.float()


def copy_robot_obs_stats(stats: dict, mean: torch.Tensor, std: torch.Tensor) -> None:
    """Copy stats["robot_obs"] into the (proprio_dim,) buffers; no-op if absent. Without a
    "mode" its mean/std are copied as given (MEAN_STD, as CALVIN's statistics have always been
    read); with one, `norm_params` turns them into (loc, scale)."""
    ro = stats.get("robot_obs")
    if ro is None:
        return
    if "mode" in ro:
        loc, scale = norm_params(ro["mode"], ro, mean.numel(), "robot_obs")
        mean.copy_(loc)
        std.copy_(scale)
        return
    m = torch.as_tensor(ro["mean"], dtype=torch.float32).flatten()
    s = torch.as_tensor(ro["std"], dtype=torch.float32).flatten()
    if m.numel() != mean.numel() or s.numel() != std.numel():
        raise ValueError(
            f"robot_obs stats have {m.numel()}/{s.numel()} entries, proprio_dim={mean.numel()}"
        )
    mean.copy_(m)
    std.copy_(s)


class CameraProprioPolicy(Policy):
    """A Policy fed camera images and proprio, with `robot_obs_mean`/`robot_obs_std` buffers.

    Shared input handling of MDT, MT-ACT and Distill-D: image preprocessing with training-only
    random shift, proprio normalisation, and storing the dataset statistics.
    """

    def __init__(self, cfg: PolicyIOConfig) -> None:
        super().__init__()
        self.cfg = cfg
        # a module's own buffers precede its submodules' entries in state_dict, so registering
        # them here, before a subclass builds its networks, keeps the checkpoint key order
        self.register_buffer("robot_obs_mean", torch.zeros(cfg.proprio_dim))
        self.register_buffer("robot_obs_std", torch.ones(cfg.proprio_dim))
        # actions: the network sees (a - action_loc) / action_scale; IDENTITY (0, 1) until
        # set_normalization is given an "action" entry. action_clip: whether sampled chunks
        # are clamped to [-1, 1] in that space (not for MEAN_STD, whose range is unbounded);
        # clip_actions mirrors it on the host so that sampling never reads a device value
        self.register_buffer("action_loc", torch.zeros(cfg.action_dim))
        self.register_buffer("action_scale", torch.ones(cfg.action_dim))
        self.register_buffer("action_clip", torch.ones((), dtype=torch.bool))
        self.clip_actions = True

    # buffers newer than some checkpoints, whose initial values act as those checkpoints did
    # (IDENTITY actions, clamped to [-1, 1]): a checkpoint without them loads with these
    DEFAULTED_BUFFERS = ("action_loc", "action_scale", "action_clip")

    def _image(self, images: torch.Tensor, size: int, pad: int) -> torch.Tensor:
        """uint8 (B, H, W, 3) -> normalised (B, 3, size, size), random-shifted in training only."""
        from models.encoders.resnet import preprocess_images, random_shift, shift_uint8

        images = images.to(self.robot_obs_mean.device)
        if self.training and pad > 0 and images.dtype == torch.uint8 and images.shape[1:3] == (size, size):
            # shifting the raw pixels first is the same result at a fraction of the cost; its
            # output is channels-last, where random_shift's was contiguous NCHW
            return preprocess_images(shift_uint8(images, pad), size)
        x = preprocess_images(images, size)
        return random_shift(x, pad) if self.training else x

    def _norm_robot_obs(self, robot_obs: torch.Tensor | None) -> torch.Tensor:
        """Raw robot_obs (B, 15) -> normalised (B, 15) with the stored statistics."""
        if robot_obs is None:
            raise ValueError("use_proprio=True needs Observation.robot_obs")
        r = robot_obs.to(self.robot_obs_mean.device, torch.float32)
        return (r - self.robot_obs_mean) / self.robot_obs_std.clamp_min(1e-6)

    def _start_noise(self, noise: torch.Tensor | None, batch_size: int) -> torch.Tensor:
        """A sampler's start (B, T, A): `noise` as float32 on the policy's device, else N(0, I)."""
        device = self.robot_obs_mean.device
        if noise is None:
            noise = torch.randn(batch_size, self.cfg.action_chunk, self.cfg.action_dim, device=device)
        return noise.to(device, torch.float32)

    def _norm_actions(self, actions: torch.Tensor) -> torch.Tensor:
        """Actions (B, T, A) in the dataset's units -> the normalised space the network learns.

        Exact for IDENTITY: (a - 0) / 1 is a, so already-normalised data (CALVIN) is untouched."""
        return (actions - self.action_loc) / self.action_scale

    def _unnorm_actions(self, actions: torch.Tensor) -> torch.Tensor:
        """Sampled actions (B, T, A), normalised -> the dataset's units (exact for IDENTITY)."""
        return actions * self.action_scale + self.action_loc

    def set_normalization(self, stats: dict) -> None:
        """Store the statistics as buffers: stats["robot_obs"] {"mean", "std"} (or with a "mode"
        and that mode's entries), stats["action"] {"mode", and "mean"/"std" or "min"/"max"}.
        Without an "action" entry the actions are IDENTITY (taken as already in [-1, 1])."""
        copy_robot_obs_stats(stats, self.robot_obs_mean, self.robot_obs_std)
        act = stats.get("action") or {"mode": "IDENTITY"}
        loc, scale = norm_params(act.get("mode", ""), act, self.action_loc.numel(), "action")
        self.action_loc.copy_(loc)
        self.action_scale.copy_(scale)
        self.clip_actions = act["mode"] != "MEAN_STD"
        self.action_clip.fill_(self.clip_actions)

    def _load_from_state_dict(self, state_dict: dict, prefix: str, *args: Any, **kwargs: Any) -> None:
        """Restore the host mirror of `action_clip` with the buffers (checkpoint loading)."""
        clip = state_dict.get(prefix + "action_clip")
        if clip is not None:
            self.clip_actions = bool(clip)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)


__all__ = [
    "Observation", "Goal", "TrainBatch", "PlayBatch", "FrozenEmbedder", "weights_digest", "Policy",
    "cat_observations", "part_means",
    "copy_robot_obs_stats", "CameraProprioPolicy", "NORM_MODES", "norm_params",
]

