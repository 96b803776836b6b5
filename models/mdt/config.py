"""MDT configuration: nested dataclasses that validate themselves, and the named presets.

Fields are plain int/float/bool/str/tuple so a YAML loader can fill them; nested sections may
also be given as dicts (converted in __post_init__).
"""

from __future__ import annotations

from dataclasses import MISSING, dataclass, field, fields, is_dataclass
from typing import Any, ClassVar

from models.diffusion.sampling import SAMPLERS, SCHEDULES


def _check(ok: bool, name: str, value: Any, why: str) -> None:
    """Raise ValueError naming the field and its value unless ok."""
    if not ok:
        raise ValueError(f"{name}={value!r}: {why}")


def _nested(obj: Any, name: str, cls: type) -> None:
    """Turn a dict-valued nested section into its dataclass (for YAML-filled configs)."""
    value = getattr(obj, name)
    if isinstance(value, dict):
        known = {f.name for f in fields(cls)}
        unknown = set(value) - known
        _check(not unknown, f"{name}", sorted(unknown), f"unknown keys for {cls.__name__}")
        setattr(obj, name, cls(**value))
    elif not isinstance(value, cls):
        raise ValueError(f"{name}={value!r}: expected {cls.__name__} or dict")


def nest_sections(obj: Any) -> None:
    """_nested for every section of a config dataclass: each field whose default is a
    dataclass (its type is read off the default, so no section is listed twice)."""
    for f in fields(obj):
        if f.default_factory is not MISSING:
            cls = type(f.default_factory())
            if is_dataclass(cls):
                _nested(obj, f.name, cls)


def check_io_sizes(cfg: Any, extra_positive: tuple[str, ...] = ()) -> None:
    """Validate the input/output sizes every policy config shares (chunk, images, proprio, shift)."""
    for name in ("action_dim", "action_chunk", "image_size_static", "image_size_gripper",
                 "proprio_dim", *extra_positive):
        _check(getattr(cfg, name) >= 1, name, getattr(cfg, name), "must be >= 1")
    for name in ("aug_shift_static", "aug_shift_gripper"):
        _check(getattr(cfg, name) >= 0, name, getattr(cfg, name), "must be >= 0")


@dataclass
class EncoderConfig:
    """Observation, goal-image and language encoders."""

    resnet_base_width: int = 64  # 64 = standard ResNet-18
    # paper: "ResNet-18 with spatial softmax pooling" (default); authors' code: "avg"
    pooling: str = "spatial_softmax"
    # "resnet": separate trainable goal ResNet-18 (paper "MDT + Goal ResNets", default: works
    # offline); "shared": the goal image goes through the static-camera ResNet (fewer
    # parameters); "clip": frozen CLIP image tower (paper Tab. hyperparameters: ViT-B/16)
    goal_encoder: str = "resnet"
    # "hashed": built-in offline bag-of-words encoder (default, no weights); "clip": frozen CLIP
    # text tower (paper Tab. hyperparameters: ViT-B/32); "precomputed": the embeddings a dataset
    # ships (CALVIN lang_clip_ViTB32), a table kept in the checkpoint (set_lang_embeddings)
    lang_encoder: str = "hashed"
    # local directories written by transformers' save_pretrained (CLIPModel or the
    # CLIP{Vision,Text}ModelWithProjection; the text one also holds the tokenizer files);
    # never downloaded. Checkpoints do not carry these frozen weights, only the paths. Empty:
    # the policy still builds (parameter counts) and fails, naming the key, at the first goal.
    clip_vision_path: str = ""
    clip_text_path: str = ""
    goal_dim: int = 512  # goal vector width (CLIP's 512 in the paper); = CLIP projection_dim
    lang_dim: int = 512  # language embedding width (CLIP text's 512 in the paper)
    lang_buckets: int = 8192  # hash buckets of the built-in text encoder

    def __post_init__(self) -> None:
        _check(self.resnet_base_width >= 1, "encoder.resnet_base_width", self.resnet_base_width, "must be >= 1")
        _check(self.pooling in ("spatial_softmax", "avg"), "encoder.pooling", self.pooling,
               "must be 'spatial_softmax' or 'avg'")
        _check(self.goal_encoder in ("resnet", "shared", "clip"), "encoder.goal_encoder",
               self.goal_encoder, "must be 'resnet', 'shared' or 'clip'")
        _check(self.lang_encoder in ("hashed", "clip", "precomputed"), "encoder.lang_encoder",
               self.lang_encoder, "must be 'hashed', 'clip' or 'precomputed'")
        for name in ("clip_vision_path", "clip_text_path"):
            _check(isinstance(getattr(self, name), str), f"encoder.{name}", getattr(self, name),
                   "must be a str (a local directory)")
        _check(self.goal_dim >= 1, "encoder.goal_dim", self.goal_dim, "must be >= 1")
        _check(self.lang_dim >= 1, "encoder.lang_dim", self.lang_dim, "must be >= 1")
        _check(self.lang_buckets >= 1, "encoder.lang_buckets", self.lang_buckets, "must be >= 1")


@dataclass
class TransformerConfig:
    """Encoder-decoder score network (paper Tab. hyperparameters, MDT column)."""

    dim: int = 512
    n_heads: int = 8
    n_enc_layers: int = 4
    n_dec_layers: int = 6
    mlp_ratio: int = 4
    attn_dropout: float = 0.3
    resid_dropout: float = 0.1
    mlp_dropout: float = 0.05
    embed_dropout: float = 0.0
    # authors' code masks cross-attention with a top-left causal mask (accidental, digest 1.8.1);
    # the paper describes none: default False
    causal_cross_attention: bool = False
    # authors' code adds no position embedding to action tokens (order only from the causal
    # mask, digest 1.8.2); default True (learned per-position embedding)
    action_pos_emb: bool = True
    # DiT adaLN-Zero (paper cites DiT): zero-init modulation, default True; authors: False
    adaln_zero_init: bool = True
    # "dit": x * (1 + scale) + shift (default, DiT); "authors": shift + x * scale
    adaln_modulation: str = "dit"
    # paper Sec. Transformer Architecture ablations: "adaln" (MDT, default) conditions the
    # decoder blocks on sigma; "token" feeds the noise embedding as one more encoder token and
    # drops adaLN (paper Abl. 1); the encoder then runs at every denoising step
    noise_conditioning: str = "adaln"
    # "encoder_decoder" (MDT, default); "encoder_free": Chi et al.'s diffusion transformer, the
    # goal/state (and noise) tokens go straight into the decoder (paper Abl. 2; n_enc_layers unused)
    architecture: str = "encoder_decoder"

    def __post_init__(self) -> None:
        for name in ("dim", "n_heads", "mlp_ratio"):
            _check(getattr(self, name) >= 1, f"transformer.{name}", getattr(self, name), "must be >= 1")
        for name in ("n_enc_layers", "n_dec_layers"):
            _check(getattr(self, name) >= 0, f"transformer.{name}", getattr(self, name), "must be >= 0")
        _check(self.dim % self.n_heads == 0, "transformer.dim", self.dim,
               f"must be divisible by n_heads={self.n_heads}")
        for name in ("attn_dropout", "resid_dropout", "mlp_dropout", "embed_dropout"):
            v = getattr(self, name)
            _check(0.0 <= v < 1.0, f"transformer.{name}", v, "must be in [0, 1)")
        _check(self.adaln_modulation in ("dit", "authors"), "transformer.adaln_modulation",
               self.adaln_modulation, "must be 'dit' or 'authors'")
        _check(self.noise_conditioning in ("adaln", "token"), "transformer.noise_conditioning",
               self.noise_conditioning, "must be 'adaln' or 'token'")
        _check(self.architecture in ("encoder_decoder", "encoder_free"), "transformer.architecture",
               self.architecture, "must be 'encoder_decoder' or 'encoder_free'")


@dataclass
class DiffusionConfig:
    """EDM diffusion settings (paper Sec. score-based policy and App. Tab. hyperparameters)."""

    sigma_data: float = 0.5
    sigma_min: float = 0.001  # training truncation and default sampling sigma_min
    sigma_max: float = 80.0
    # sampling sigma_min: paper 0.001 (default); the authors' standalone eval uses 1.0
    sampling_sigma_min: float = 0.001
    sampling_steps: int = 10  # paper Tab. hyperparameters "Sampling Steps 10"
    # where sampling starts; None: sigma_max (paper and authors: 80)
    sampling_sigma_max: float | None = None
    # paper Tab. hyperparameters "Sampler DDIM" (default); also euler (= DDIM in exact
    # arithmetic for EDM's sigma(t) = t, Karras et al. 2022 Sec. 3), heun, dpmpp_2m
    sampler: str = "ddim"
    # paper Tab. hyperparameters "Time steps Exponential" (default); or karras (EDM Eq. 5)
    schedule: str = "exponential"
    karras_rho: float = 7.0  # rho of the karras schedule (EDM's 7)
    # log-logistic density of ln(sigma): loc = ln(sigma_data) (authors), scale 0.5
    density_scale: float = 0.5

    # fields that only change sampling: a checkpoint may be evaluated with other values
    EVAL_TIME_FIELDS: ClassVar[tuple[str, ...]] = (
        "sampling_sigma_min", "sampling_steps", "sampling_sigma_max", "sampler", "schedule",
        "karras_rho",
    )

    def __post_init__(self) -> None:
        _check(self.sigma_data > 0, "diffusion.sigma_data", self.sigma_data, "must be > 0")
        _check(self.sigma_min > 0, "diffusion.sigma_min", self.sigma_min, "must be > 0")
        _check(self.sigma_max > self.sigma_min, "diffusion.sigma_max", self.sigma_max,
               f"must be > sigma_min={self.sigma_min}")
        _check(self.sampling_sigma_max is None or self.sampling_sigma_max > 0,
               "diffusion.sampling_sigma_max", self.sampling_sigma_max, "must be > 0 or null")
        top = self.start_sigma
        _check(0 < self.sampling_sigma_min <= top, "diffusion.sampling_sigma_min",
               self.sampling_sigma_min, f"must be in (0, sampling sigma_max={top}]")
        _check(self.sampling_steps >= 1, "diffusion.sampling_steps", self.sampling_steps, "must be >= 1")
        _check(self.sampler in SAMPLERS, "diffusion.sampler", self.sampler,
               f"must be one of {', '.join(SAMPLERS)}")
        _check(self.schedule in SCHEDULES, "diffusion.schedule", self.schedule,
               f"must be one of {', '.join(SCHEDULES)}")
        _check(self.karras_rho > 0, "diffusion.karras_rho", self.karras_rho, "must be > 0")
        _check(self.density_scale > 0, "diffusion.density_scale", self.density_scale, "must be > 0")

    @property
    def start_sigma(self) -> float:
        """The sigma sampling starts from: sampling_sigma_max, else sigma_max."""
        return self.sigma_max if self.sampling_sigma_max is None else self.sampling_sigma_max


@dataclass
class MGFConfig:
    """Masked Generative Foresight head (paper Tab. MGF model hyperparameters)."""

    enabled: bool = True
    weight: float = 0.1  # alpha in paper Eq. (L_MDT); authors' code uses 1.0
    foresight: int = 3  # v: reconstruct the static image v frames ahead
    image_size: int = 112
    patch_size: int = 16
    dim: int = 192
    n_layers: int = 6
    n_heads: int = 8
    mlp_ratio: int = 4
    mask_ratio: float = 0.75
    # paper table True (default); the authors' code does not apply it (digest 1.8.6)
    norm_pixel_loss: bool = True

    def __post_init__(self) -> None:
        _check(self.weight >= 0, "mgf.weight", self.weight, "must be >= 0")
        _check(self.foresight >= 1, "mgf.foresight", self.foresight, "must be >= 1")
        _check(self.patch_size >= 1, "mgf.patch_size", self.patch_size, "must be >= 1")
        _check(self.image_size >= self.patch_size and self.image_size % self.patch_size == 0,
               "mgf.image_size", self.image_size, f"must be a multiple of patch_size={self.patch_size}")
        _check(self.dim >= 1 and self.dim % self.n_heads == 0, "mgf.dim", self.dim,
               f"must be >= 1 and divisible by n_heads={self.n_heads}")
        _check(self.n_layers >= 0, "mgf.n_layers", self.n_layers, "must be >= 0")
        _check(self.mlp_ratio >= 1, "mgf.mlp_ratio", self.mlp_ratio, "must be >= 1")
        _check(0.0 < self.mask_ratio <= 1.0, "mgf.mask_ratio", self.mask_ratio, "must be in (0, 1]")


@dataclass
class CLAConfig:
    """Contrastive Latent Alignment (paper Eq. clip loss)."""

    enabled: bool = True
    weight: float = 0.1  # beta in paper Eq. (L_MDT); authors' code uses 1.0
    # paper Tab. hyperparameters "Single Token 1": encoder output token 1 = static camera
    token_index: int = 1
    init_temperature: float = 0.07

    def __post_init__(self) -> None:
        _check(self.weight >= 0, "cla.weight", self.weight, "must be >= 0")
        _check(self.token_index >= 0, "cla.token_index", self.token_index, "must be >= 0")
        _check(self.init_temperature > 0, "cla.init_temperature", self.init_temperature, "must be > 0")


@dataclass
class MDTConfig:
    """Everything that defines an MDT policy."""

    action_dim: int = 7
    action_chunk: int = 10  # T, paper Tab. hyperparameters "Action Chunk Size"
    image_size_static: int = 224
    image_size_gripper: int = 84
    # MDT uses no proprioception (paper); the smoke preset turns it on so that a tiny model learns
    # in minutes (a documented deviation): one extra encoder token from normalised robot_obs
    use_proprio: bool = False
    proprio_dim: int = 15
    # DrQ random-shift padding in pixels, training only (authors' transforms: 10 / 4)
    aug_shift_static: int = 10
    aug_shift_gripper: int = 4
    # run the transformer encoder once per chunk; False re-runs it at every denoising step
    # (the authors' behaviour), kept for benchmarking. Both give the same actions.
    cache_encoder: bool = True
    # training: one ResNet + encoder pass over vis, lang and CLA windows together (default);
    # False runs them separately as the authors do (same loss, kept for benchmarking)
    fuse_batches: bool = True
    # pretraining on action-free demonstrations (LIBERO-90 video, paper Sec. pretraining study):
    # compute_loss drops L_SM and trains with MGF + CLA only (the decoder gets no gradient)
    action_free: bool = False
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    transformer: TransformerConfig = field(default_factory=TransformerConfig)
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    mgf: MGFConfig = field(default_factory=MGFConfig)
    cla: CLAConfig = field(default_factory=CLAConfig)

    def __post_init__(self) -> None:
        nest_sections(self)
        check_io_sizes(self)
        _check(not self.action_free or self.mgf.enabled or self.cla.enabled, "action_free",
               self.action_free, "needs mgf.enabled or cla.enabled (no loss is left otherwise)")
        _check(self.cla.token_index < self.n_encoder_tokens, "cla.token_index", self.cla.token_index,
               f"must be < number of encoder tokens ({self.n_encoder_tokens})")

    @property
    def n_encoder_tokens(self) -> int:
        """Encoder sequence length: goal, static, gripper (, proprio)."""
        return 3 + int(self.use_proprio)


def paper_config() -> MDTConfig:
    """MDT as in the paper's CALVIN hyperparameter tables (Tab. hyperparameters, Tab. MGF)."""
    return MDTConfig()


def smoke_config() -> MDTConfig:
    """A tiny MDT that learns on 2 CPU cores in minutes (96 px static, 64 px gripper, D 128).

    Deviations from the paper, all for speed on 2 cores: small images and widths, 2 + 2 layers,
    no dropout, a proprio token (use_proprio), and MGF on the 96 px static image itself.
    """
    return MDTConfig(
        image_size_static=96,
        image_size_gripper=64,
        use_proprio=True,
        aug_shift_static=4,
        aug_shift_gripper=3,
        # width 8 (channels 8-64): three ResNet passes per window dominate the step on 2 cores,
        # and width 16 alone would take ~0.3 s per 32 + 32 step there
        encoder=EncoderConfig(resnet_base_width=8, goal_dim=128, lang_dim=128),
        transformer=TransformerConfig(
            dim=128, n_heads=4, n_enc_layers=2, n_dec_layers=2,
            attn_dropout=0.0, resid_dropout=0.0, mlp_dropout=0.0,
        ),
        mgf=MGFConfig(image_size=96, patch_size=16, dim=64, n_layers=2, n_heads=4),
    )


def paper_clip_config(clip_vision_path: str = "", clip_text_path: str = "") -> MDTConfig:
    """The paper's main setup: `paper` with frozen CLIP goal encoders (Tab. hyperparameters).

    Needs local CLIP weights (ViT-B/16 image, ViT-B/32 text) in encoder.clip_vision_path and
    encoder.clip_text_path; without them it builds (e.g. to count parameters) but raises,
    naming the key, at the first goal it encodes.
    """
    cfg = paper_config()
    cfg.encoder = EncoderConfig(goal_encoder="clip", lang_encoder="clip",
                                clip_vision_path=clip_vision_path, clip_text_path=clip_text_path)
    return cfg


PRESETS = {"paper": paper_config, "paper_clip": paper_clip_config, "smoke": smoke_config}


def config_to_dict(cfg: Any) -> dict:
    """A nested plain dict of a config dataclass (for logging or YAML)."""
    out = {}
    for f in fields(cfg):
        v = getattr(cfg, f.name)
        out[f.name] = config_to_dict(v) if is_dataclass(v) else v
    return out


__all__ = [
    "check_io_sizes",
    "EncoderConfig", "TransformerConfig", "DiffusionConfig", "MGFConfig", "CLAConfig",
    "MDTConfig", "PRESETS", "paper_config", "paper_clip_config", "smoke_config", "config_to_dict",
]
