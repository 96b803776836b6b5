"""MT-ACT configuration (paper Tab. hyperparameters, MT-ACT column) and its named presets.

Reuses MDT's encoder and MGF sections so that a sweep compares like with like; the MGF head
is off by default and `mgf.enabled=true` gives the paper's "MT-ACT + L_MGF" (Tab. MT-ACT
ablations).

Size: the paper's table gives 122 M trainable parameters but not the FFN width or the number of
ResNets. Its listed architecture with ACT's FFN width 3200 is 75.6 M without the goal-image
ResNet (which stands in for the paper's frozen CLIP, as in MDT), 87.3 M with it. Reaching 122 M
with these layer counts would need an FFN of about 7700 or some 46 M parameters the table does
not list (e.g. two more ResNet-18s); neither is guessed here.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from models.config import (
    PolicyIOConfig,
    check_at_least,
    check_choice,
    check_divisible_by_heads,
    check_dropouts,
)
from models.mdt.config import EncoderConfig, MGFConfig, smoke_scale


@dataclass
class ACTTransformerConfig:
    """The encoder-decoder over [z, goal, (proprio), image tokens] and the T action queries."""

    dim: int = 512  # paper: Hidden Dimension 512
    n_heads: int = 8
    n_enc_layers: int = 4
    n_dec_layers: int = 6
    # ACT's dim_feedforward (Zhao et al. 2023, detr/main.py default); the paper does not list it
    ff_dim: int = 3200
    attn_dropout: float = 0.1  # paper: Attention / Residual / MLP dropout 0.1
    resid_dropout: float = 0.1
    mlp_dropout: float = 0.1
    # "feature_map": one token per ResNet-18 feature-map cell (ACT, default); "pooled": one
    # spatial-softmax token per camera, as MDT tokenises its images
    image_tokens: str = "feature_map"

    def __post_init__(self) -> None:
        check_at_least(self, "transformer", ("dim", "n_heads", "ff_dim", "n_enc_layers", "n_dec_layers"), 1)
        check_divisible_by_heads(self, "transformer")
        check_dropouts(self, "transformer", ("attn_dropout", "resid_dropout", "mlp_dropout"))
        check_choice(self, "transformer", "image_tokens", ("feature_map", "pooled"))


@dataclass
class CVAEConfig:
    """The CVAE action encoder q(z | actions) and its KL weight."""

    latent_dim: int = 32  # paper: Latent z dim 32
    kl_weight: float = 50.0  # paper: Kl-beta 50 (ACT's default is 10)
    dim: int = 192  # paper: Action Encoder Hidden Dim 192
    n_layers: int = 2  # paper: Action Encoder Layers 2
    n_heads: int = 8
    mlp_ratio: int = 4

    def __post_init__(self) -> None:
        check_at_least(self, "cvae", ("latent_dim",), 1)
        check_at_least(self, "cvae", ("kl_weight",), 0)
        check_at_least(self, "cvae", ("n_layers", "mlp_ratio", "dim"), 1)
        check_divisible_by_heads(self, "cvae")


def _mgf_off() -> MGFConfig:
    """MGF section of MT-ACT: the MDT head's defaults, switched off (plain MT-ACT)."""
    return MGFConfig(enabled=False)


@dataclass
class MTACTConfig(PolicyIOConfig):
    """Everything that defines an MT-ACT policy.

    use_proprio: off in the paper preset as for MDT; on (smoke preset), a proprio token that
    the CVAE encoder also sees, as ACT's joint token.
    """

    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    transformer: ACTTransformerConfig = field(default_factory=ACTTransformerConfig)
    cvae: CVAEConfig = field(default_factory=CVAEConfig)
    mgf: MGFConfig = field(default_factory=_mgf_off)


def paper_config() -> MTACTConfig:
    """MT-ACT as in the paper's hyperparameter table (MT-ACT column)."""
    return MTACTConfig()


def smoke_config() -> MTACTConfig:
    """A tiny MT-ACT at the MDT smoke scale: 96/64 px, width-8 ResNets, D 128, 2 + 2 layers.

    Deviations from the paper, all for speed on 2 cores (as MDT smoke): small images and
    widths, no dropout, a proprio token; MGF (when enabled) on the 96 px static image.
    """
    return MTACTConfig(
        **smoke_scale(),
        transformer=ACTTransformerConfig(
            dim=128, n_heads=4, n_enc_layers=2, n_dec_layers=2, ff_dim=512,
            attn_dropout=0.0, resid_dropout=0.0, mlp_dropout=0.0,
        ),
        cvae=CVAEConfig(dim=64, n_layers=1, n_heads=4),
        mgf=MGFConfig(enabled=False, image_size=96, patch_size=16, dim=64, n_layers=2, n_heads=4),
    )


PRESETS = {"paper": paper_config, "smoke": smoke_config}

__all__ = ["ACTTransformerConfig", "CVAEConfig", "MTACTConfig", "PRESETS", "paper_config", "smoke_config"]
