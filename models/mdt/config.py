"""MDT configuration: nested dataclasses that validate themselves, and the named presets.

The input/output fields, the validators and the section nesting are models.config's, the
diffusion section is models.diffusion.config's; MT-ACT and Distill-D reuse the encoder and MGF
sections defined here.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from models.config import (
    FastPathConfig,
    PolicyIOConfig,
    check,
    check_at_least,
    check_choice,
    check_divisible_by_heads,
    check_dropouts,
    check_positive,
)
from models.diffusion.config import DiffusionConfig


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
    # a frozen goal encoder (clip; MDT-V's shared token path) takes the goal embeddings that the
    # training data precomputed once per frame ("auto", used when the batch carries them); the
    # cached ones are of the un-shifted goal image, so the goal's random shift is gone (the
    # authors encode a shifted goal at every step: "off"; docs/reference_impl.md, "Frozen CLIP
    # cost per step"). Trainable goal encoders (resnet, shared in MDT) are never cached.
    goal_cache: str = "auto"

    def __post_init__(self) -> None:
        check_at_least(self, "encoder", ("resnet_base_width",), 1)
        check_choice(self, "encoder", "goal_cache", ("auto", "off"))
        check_choice(self, "encoder", "pooling", ("spatial_softmax", "avg"))
        check_choice(self, "encoder", "goal_encoder", ("resnet", "shared", "clip"))
        check_choice(self, "encoder", "lang_encoder", ("hashed", "clip", "precomputed"))
        for name in ("clip_vision_path", "clip_text_path"):
            check(isinstance(getattr(self, name), str), f"encoder.{name}", getattr(self, name),
                  "must be a str (a local directory)")
        check_at_least(self, "encoder", ("goal_dim", "lang_dim", "lang_buckets"), 1)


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
    # authors' code masks cross-attention with a top-left causal mask (accidental;
    # docs/reference_impl.md, "Causal mask on decoder cross-attention");
    # the paper describes none: default False
    causal_cross_attention: bool = False
    # authors' code adds no position embedding to action tokens (order only from the causal
    # mask; docs/reference_impl.md, "No position embedding on action tokens"); default True
    # (learned per-position embedding)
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
        check_at_least(self, "transformer", ("dim", "n_heads", "mlp_ratio"), 1)
        check_at_least(self, "transformer", ("n_enc_layers", "n_dec_layers"), 0)
        check_divisible_by_heads(self, "transformer")
        check_dropouts(self, "transformer", ("attn_dropout", "resid_dropout", "mlp_dropout", "embed_dropout"))
        check_choice(self, "transformer", "adaln_modulation", ("dit", "authors"))
        check_choice(self, "transformer", "noise_conditioning", ("adaln", "token"))
        check_choice(self, "transformer", "architecture", ("encoder_decoder", "encoder_free"))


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
    # paper table True (default); the authors' code does not apply it (docs/reference_impl.md,
    # "Pixel-normalised MGF loss not applied")
    norm_pixel_loss: bool = True

    def __post_init__(self) -> None:
        check_at_least(self, "mgf", ("weight",), 0)
        check_at_least(self, "mgf", ("foresight", "patch_size"), 1)
        check(self.image_size >= self.patch_size and self.image_size % self.patch_size == 0,
              "mgf.image_size", self.image_size, f"must be a multiple of patch_size={self.patch_size}")
        check_at_least(self, "mgf", ("dim",), 1)
        check_divisible_by_heads(self, "mgf")
        check_at_least(self, "mgf", ("n_layers",), 0)
        check_at_least(self, "mgf", ("mlp_ratio",), 1)
        check(0.0 < self.mask_ratio <= 1.0, "mgf.mask_ratio", self.mask_ratio, "must be in (0, 1]")


@dataclass
class CLAConfig:
    """Contrastive Latent Alignment (paper Eq. clip loss)."""

    enabled: bool = True
    weight: float = 0.1  # beta in paper Eq. (L_MDT); authors' code uses 1.0
    # paper Tab. hyperparameters "Single Token 1": encoder output token 1 = static camera
    token_index: int = 1
    init_temperature: float = 0.07
    # data-parallel training: gather the embeddings of every rank before the loss, so the
    # InfoNCE sees the global batch's negatives (authors' use_distributed_clip); no effect on
    # one process
    distributed_negatives: bool = True

    def __post_init__(self) -> None:
        check_at_least(self, "cla", ("weight", "token_index"), 0)
        check_positive(self, "cla", ("init_temperature",))


@dataclass
class MDTConfig(PolicyIOConfig):
    """Everything that defines an MDT policy.

    use_proprio: MDT uses no proprioception (paper); on (smoke preset), the normalised robot_obs
    becomes one extra encoder token.
    """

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
    fast: FastPathConfig = field(default_factory=FastPathConfig)

    def __post_init__(self) -> None:
        super().__post_init__()
        check(not self.action_free or self.mgf.enabled or self.cla.enabled, "action_free",
              self.action_free, "needs mgf.enabled or cla.enabled (no loss is left otherwise)")
        check(self.cla.token_index < self.n_encoder_tokens, "cla.token_index", self.cla.token_index,
              f"must be < number of encoder tokens ({self.n_encoder_tokens})")

    @property
    def n_encoder_tokens(self) -> int:
        """Encoder sequence length: goal, static, gripper (, proprio)."""
        return 3 + int(self.use_proprio)


def paper_config() -> MDTConfig:
    """MDT as in the paper's CALVIN hyperparameter tables (Tab. hyperparameters, Tab. MGF)."""
    return MDTConfig()


def smoke_scale() -> dict[str, Any]:
    """Keyword arguments for MDT smoke's input sizes and encoders, shared by the baselines' smoke presets."""
    return dict(
        image_size_static=96,
        image_size_gripper=64,
        use_proprio=True,
        aug_shift_static=4,
        aug_shift_gripper=3,
        # width 8 (channels 8-64): three ResNet passes per window dominate the step on 2 cores,
        # and width 16 alone would take ~0.3 s per 32 + 32 step there
        encoder=EncoderConfig(resnet_base_width=8, goal_dim=128, lang_dim=128),
    )


def smoke_config() -> MDTConfig:
    """A tiny MDT that learns on 2 CPU cores in minutes (96 px static, 64 px gripper, D 128).

    Deviations from the paper, all for speed on 2 cores: small images and widths, 2 + 2 layers,
    no dropout, a proprio token (use_proprio), and MGF on the 96 px static image itself.
    """
    return MDTConfig(
        **smoke_scale(),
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


__all__ = [
    "EncoderConfig", "TransformerConfig", "MGFConfig", "CLAConfig",
    "MDTConfig", "PRESETS", "paper_config", "paper_clip_config", "smoke_scale", "smoke_config",
]
