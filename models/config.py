"""What every policy config shares: validators, section nesting, and the input/output fields.

Fields are plain int/float/bool/str/tuple so a YAML loader can fill them; nested sections may
also be given as dicts (converted in __post_init__ by nest_sections). Error messages name the
dotted key ("transformer.dim=100: ...") so that a bad override can be found in a YAML file.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import MISSING, dataclass, fields, is_dataclass
from typing import Any, ClassVar


def check(ok: bool, name: str, value: Any, why: str) -> None:
    """Raise ValueError naming the field and its value unless ok."""
    if not ok:
        raise ValueError(f"{name}={value!r}: {why}")


def _key(section: str, name: str) -> str:
    """The dotted key of a field in a section ('' = the top level)."""
    return f"{section}.{name}" if section else name


def check_at_least(cfg: Any, section: str, names: Iterable[str], minimum: int) -> None:
    """Raise unless every named field of cfg is >= minimum (sizes >= 1, layer counts >= 0)."""
    for name in names:
        value = getattr(cfg, name)
        check(value >= minimum, _key(section, name), value, f"must be >= {minimum}")


def check_positive(cfg: Any, section: str, names: Iterable[str]) -> None:
    """Raise unless every named field of cfg is > 0 (noise levels, temperatures, scales)."""
    for name in names:
        value = getattr(cfg, name)
        check(value > 0, _key(section, name), value, "must be > 0")


def check_divisible_by_heads(cfg: Any, section: str, dim: str = "dim", heads: str = "n_heads") -> None:
    """Raise unless the width field `dim` of cfg splits evenly into `heads` attention heads."""
    d, h = getattr(cfg, dim), getattr(cfg, heads)
    check(d % h == 0, _key(section, dim), d, f"must be divisible by {heads}={h}")


def check_dropouts(cfg: Any, section: str, names: Iterable[str]) -> None:
    """Raise unless every named dropout probability of cfg is in [0, 1)."""
    for name in names:
        value = getattr(cfg, name)
        check(0.0 <= value < 1.0, _key(section, name), value, "must be in [0, 1)")


def check_choice(cfg: Any, section: str, name: str, choices: tuple[str, ...]) -> None:
    """Raise unless field `name` of cfg is one of `choices` (message: "must be 'a', 'b' or 'c'")."""
    quoted = [repr(c) for c in choices]
    listed = quoted[0] if len(quoted) == 1 else f"{', '.join(quoted[:-1])} or {quoted[-1]}"
    value = getattr(cfg, name)
    check(value in choices, _key(section, name), value, f"must be {listed}")


def _nested(obj: Any, name: str, cls: type) -> None:
    """Turn a dict-valued nested section into its dataclass (for YAML-filled configs)."""
    value = getattr(obj, name)
    if isinstance(value, dict):
        known = {f.name for f in fields(cls)}
        unknown = set(value) - known
        check(not unknown, f"{name}", sorted(unknown), f"unknown keys for {cls.__name__}")
        setattr(obj, name, cls(**value))
    elif not isinstance(value, cls):
        raise ValueError(f"{name}={value!r}: expected {cls.__name__} or dict")


def nest_sections(obj: Any) -> None:
    """Convert every section of a config dataclass given as a dict: each field whose default is
    a dataclass (its type is read off the default, so no section is listed twice)."""
    for f in fields(obj):
        if f.default_factory is not MISSING:
            cls = type(f.default_factory())
            if is_dataclass(cls):
                _nested(obj, f.name, cls)


def check_io_sizes(cfg: Any) -> None:
    """Validate the input/output sizes every policy config shares (chunk, images, proprio, shift)."""
    check_at_least(cfg, "", ("action_dim", "action_chunk", "image_size_static", "image_size_gripper",
                             "proprio_dim"), 1)
    check_at_least(cfg, "", ("aug_shift_static", "aug_shift_gripper"), 0)


@dataclass
class PolicyIOConfig:
    """The inputs and outputs of a camera + proprio policy; the first fields of every policy config.

    Defaults are the CALVIN setup of the MDT paper, which MT-ACT and Distill-D share for a fair
    comparison; a subclass redeclares a field where its paper differs (the field keeps its place).
    A subclass's __post_init__ calls this one first: it nests the sections and checks the sizes.
    """

    action_dim: int = 7
    action_chunk: int = 10  # T, paper Tab. hyperparameters "Action Chunk Size" (MDT, MT-ACT)
    image_size_static: int = 224
    image_size_gripper: int = 84
    # no paper preset uses proprioception; the smoke presets turn it on so that a tiny model
    # learns in minutes (a documented deviation); each config class's docstring says where the
    # normalised robot_obs enters
    use_proprio: bool = False
    proprio_dim: int = 15
    # DrQ random-shift padding in pixels, training only (authors' transforms: 10 / 4); the
    # baselines use the same augmentation as MDT
    aug_shift_static: int = 10
    aug_shift_gripper: int = 4

    def __post_init__(self) -> None:
        nest_sections(self)
        check_io_sizes(self)


@dataclass
class FastPathConfig:
    """Speed switches that keep a policy's function: with any of them the outputs agree with the
    plain path up to float rounding (tests/test_fast_path.py); each one's gain is printed by
    `python -m benchmarks.perf_targets --switches`. All but channels_last apply at evaluation
    of a trained checkpoint too (EVAL_TIME_FIELDS)."""

    # sampling: the decoder's noise embeddings and adaLN modulations, and its cross-attention
    # to the fixed context with the q and output projections folded in, computed once per chunk
    # instead of at every denoising step (they depend only on sigma or on the context)
    precompute: bool = True
    # with precompute, on the CPU in fp32 without compile: the transformer's linear layers of at
    # least 512 x 512 weights run oneDNN on weights reordered once (models/fastpath.py,
    # PACK_MIN_WEIGHTS); smaller ones, where oneDNN's call overhead loses, stay on MKL
    packed_linear: bool = True
    # ResNet weights and activations in channels-last memory (faster mkldnn convolutions on CPU)
    channels_last: bool = True
    # torch.compile of the encoders and the decoder step: "off", or a compile mode ("default",
    # "max-autotune-no-cudagraphs"; "reduce-overhead" also captures CUDA graphs on a GPU)
    compile: str = "off"
    # CUDA only: the whole sampling loop (after the observation encoders) replayed as one CUDA
    # graph per batch size; ignored on CPU
    cuda_graphs: bool = False
    # predict_actions under autocast: "float32" (off) or "bfloat16" (on a GPU; on a CPU without
    # bf16 units it is slower)
    inference_dtype: str = "float32"

    EVAL_TIME_FIELDS: ClassVar[tuple[str, ...]] = ("precompute", "packed_linear", "compile", "cuda_graphs",
                                                  "inference_dtype")

    def __post_init__(self) -> None:
        check_choice(self, "fast", "compile", ("off", "default", "reduce-overhead", "max-autotune-no-cudagraphs"))
        check_choice(self, "fast", "inference_dtype", ("float32", "bfloat16"))


def config_to_dict(cfg: Any) -> dict:
    """A nested plain dict of a config dataclass (for logging or YAML)."""
    out = {}
    for f in fields(cfg):
        v = getattr(cfg, f.name)
        out[f.name] = config_to_dict(v) if is_dataclass(v) else v
    return out


__all__ = [
    "check", "check_at_least", "check_positive", "check_divisible_by_heads", "check_dropouts", "check_choice",
    "nest_sections", "check_io_sizes", "PolicyIOConfig", "FastPathConfig", "config_to_dict",
]
