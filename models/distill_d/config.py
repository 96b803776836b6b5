"""Distill-D configuration (paper Tab. Distill-D hyperparameters) and its named presets.

The diffusion section is MDT's own dataclass (models.diffusion.config): same continuous-time
EDM, noise density, sigma range, exponential schedule and DDIM sampler as MDT (paper: "to
guarantee a fair comparison").
"""

from __future__ import annotations

from dataclasses import dataclass, field

from models.config import PolicyIOConfig, check, check_at_least
from models.diffusion.config import DiffusionConfig
from models.mdt.config import EncoderConfig, smoke_scale


@dataclass
class UNetConfig:
    """Chi et al.'s ConditionalUnet1D (diffusion_policy, FiLM on a global condition vector)."""

    down_dims: tuple[int, ...] = (512, 1024, 2048)  # paper: Channel Dimensions [512, 1024, 2048]
    step_embed_dim: int = 256  # paper: Timestep-embed Dimensions 256
    kernel_size: int = 5  # Chi et al. defaults
    n_groups: int = 8
    # FiLM predicts scale and bias (Chi et al.'s image policies: cond_predict_scale=True)
    cond_predict_scale: bool = True

    def __post_init__(self) -> None:
        self.down_dims = tuple(self.down_dims)
        check(len(self.down_dims) >= 1 and all(isinstance(d, int) and d >= 1 for d in self.down_dims),
              "unet.down_dims", self.down_dims, "must be a non-empty list of ints >= 1")
        check(all(d % self.n_groups == 0 for d in self.down_dims), "unet.down_dims", self.down_dims,
              f"every width must be divisible by n_groups={self.n_groups}")
        check_at_least(self, "unet", ("step_embed_dim",), 2)
        check(self.kernel_size >= 1 and self.kernel_size % 2 == 1, "unet.kernel_size", self.kernel_size,
              "must be an odd int >= 1")
        check_at_least(self, "unet", ("n_groups",), 1)


@dataclass
class DistillDConfig(PolicyIOConfig):
    """Everything that defines a Distill-D policy.

    use_proprio: as for MDT, off in the paper preset; on (smoke preset), the normalised
    robot_obs is appended to the FiLM condition (Chi et al. concatenate low-dim observations
    the same way).
    """

    action_chunk: int = 8  # T, paper Tab. Distill-D "Action Chunk Size" 8
    # paper: ResNet-18 image features; 512 = a ResNet-18's final width, the paper's feature size
    obs_feature_dim: int = 512
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    unet: UNetConfig = field(default_factory=UNetConfig)
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)

    def __post_init__(self) -> None:
        super().__post_init__()
        check_at_least(self, "", ("obs_feature_dim",), 1)
        factor = 2 ** (len(self.unet.down_dims) - 1)  # the U-Net halves T at every level but the last
        check(self.action_chunk % factor == 0, "action_chunk", self.action_chunk,
              f"must be divisible by {factor} for {len(self.unet.down_dims)} U-Net levels")

    @property
    def global_cond_dim(self) -> int:
        """Width of the FiLM condition: static + gripper features, goal (, proprio)."""
        return 2 * self.obs_feature_dim + self.encoder.goal_dim + (self.proprio_dim if self.use_proprio else 0)


def paper_config() -> DistillDConfig:
    """Distill-D as in the paper's table (channels [512, 1024, 2048], chunk 8, embed 256)."""
    return DistillDConfig()


def smoke_config() -> DistillDConfig:
    """A tiny Distill-D at the MDT smoke scale: 96/64 px, width-8 ResNets, channels [64, 128, 256].

    Deviations from the paper, all for speed on 2 cores (as MDT smoke): small images, widths and
    features, and normalised proprio in the condition.
    """
    return DistillDConfig(
        **smoke_scale(),
        obs_feature_dim=128,
        unet=UNetConfig(down_dims=(64, 128, 256), step_embed_dim=64),
    )


PRESETS = {"paper": paper_config, "smoke": smoke_config}

__all__ = ["UNetConfig", "DistillDConfig", "PRESETS", "paper_config", "smoke_config"]
