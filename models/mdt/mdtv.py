"""MDT-V: a frozen image-token encoder and a Perceiver resampler in front of MDT's transformer.

Paper Sec. MDT encoder: "Each image is embedded into 196 latent tokens by Voltron. The Perceiver
module ... compress[es] these Voltron tokens into a total of 3 latent tokens"; the encoder-decoder,
MGF and CLA are MDT's. CLA pools the encoder tokens with MAP (paper Sec. aligning latent
goal-conditioned representations). Sizes: paper Tab. hyperparameters, MDT-V column (D 384,
4 encoder and 4 decoder layers, 8 heads, 40.0 M trainable); Perceiver depth 6, 8 heads of 64,
3 latents as the authors' `mdtv_agent.yaml`.

The token encoder is pluggable: Voltron V-Cond (`kind="voltron"`, needs `voltron-robotics` and
its weights on disk) or the offline ViT-S/16 (`kind="vit"`, random init from a seed or a local
state_dict file; the default, since no weights can be downloaded here). It is frozen: eval mode,
no gradients, not in the optimiser. Its outputs per frame and camera can be cached beside the
dataset (`frozen_embedders`): the goal image's tokens with encoder.goal_cache="auto" (default,
goal_encoder="shared"), the observations' with token_encoder.obs_cache="auto" (off by default:
cached observation tokens are of un-shifted images, so the observations' random shift is gone,
while the authors encode shifted images at every step).

Shapes: B batch, N_img tokens per image, L latents, D transformer width, D_tok token width.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import torch
import torch.nn.functional as F
from torch import nn

from models.config import check, check_at_least, check_choice, check_divisible_by_heads
from models.encoders.perceiver import PerceiverResampler
from models.encoders.resnet import IMAGE_MEAN, IMAGE_STD
from models.encoders.vit import ViTTokenEncoder, load_vit_weights
from models.mdt.config import EncoderConfig, MDTConfig, TransformerConfig
from models.mdt.config import smoke_config as mdt_smoke_config
from models.mdt.policy import FROZEN_CACHE_VERSION, MDTPolicy
from models.mdt.pooling import MAPPooling
from models.policy import FrozenEmbedder, Observation, weights_digest

# what pretrained ViTs expect (Voltron's `preprocess`, DINO / timm ImageNet ViT-S)
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass
class TokenEncoderConfig:
    """The frozen image-token encoder (paper: Voltron V-Cond, a ViT-S/16)."""

    # "vit": offline ViT (default; random or a local state_dict); "voltron": V-Cond from disk
    kind: str = "vit"
    image_size: int = 224  # both cameras are resized to this (authors: gripper 84 -> 224)
    patch_size: int = 16  # 224 / 16 = 14 x 14 = 196 tokens per image (paper)
    dim: int = 384
    depth: int = 12
    n_heads: int = 6
    mlp_ratio: int = 4
    # vit: a local state_dict file with timm ViT names, "" = random init from `seed`;
    # voltron: the cache folder that holds v-cond/ and hf-cache/ (never downloaded)
    weights_path: str = ""
    seed: int = 0
    # input normalisation: "imagenet" (what Voltron and ImageNet ViTs expect, default);
    # "authors": ImageNet normalisation on top of CLIP-normalised images (docs/reference_impl.md,
    # "Voltron normalisation")
    normalization: str = "imagenet"
    # keep the frozen weights in checkpoints (True); False rebuilds them from seed / files on
    # load. Voltron is never saved (its DistilBERT and MAE decoder would come along)
    save_weights: bool = True
    # "auto": training reads the observation tokens of both cameras from a per-frame cache
    # (no random shift on the observations then); "off" (default): encoded at every step from
    # shifted images, as the authors do
    obs_cache: str = "off"

    def __post_init__(self) -> None:
        check_choice(self, "token_encoder", "kind", ("vit", "voltron"))
        check_at_least(self, "token_encoder", ("image_size", "patch_size", "dim", "depth", "n_heads", "mlp_ratio"), 1)
        check(self.image_size % self.patch_size == 0, "token_encoder.image_size", self.image_size,
              f"must be a multiple of patch_size={self.patch_size}")
        check_divisible_by_heads(self, "token_encoder")
        check(isinstance(self.weights_path, str), "token_encoder.weights_path", self.weights_path,
              "must be a str (a local path or '')")
        check_choice(self, "token_encoder", "normalization", ("imagenet", "authors"))
        check_choice(self, "token_encoder", "obs_cache", ("auto", "off"))

    @property
    def n_tokens(self) -> int:
        """Tokens per image."""
        return (self.image_size // self.patch_size) ** 2


@dataclass
class PerceiverConfig:
    """Perceiver resampler (authors' mdtv_agent.yaml: depth 6, 8 heads of 64, 3 latents)."""

    depth: int = 6
    n_heads: int = 8
    dim_head: int = 64
    n_latents: int = 3  # paper: "a total of 3 latent tokens"
    ff_mult: int = 4

    def __post_init__(self) -> None:
        check_at_least(self, "perceiver", [f.name for f in fields(self)], 1)


@dataclass
class MAPConfig:
    """MAP pooling for CLA (paper Tab. hyperparameters "Contrastive Projection: MAP")."""

    # the authors pass 8 heads to Voltron's MAPBlock, which doubles them internally
    n_heads: int = 16
    mlp_ratio: int = 4

    def __post_init__(self) -> None:
        check_at_least(self, "map", ("n_heads", "mlp_ratio"), 1)


def _mdtv_transformer() -> TransformerConfig:
    """Paper Tab. hyperparameters, MDT-V column: D 384, 4 + 4 layers, 8 heads."""
    return TransformerConfig(dim=384, n_heads=8, n_enc_layers=4, n_dec_layers=4)


def _mdtv_encoder() -> EncoderConfig:
    """Goal encoders: the goal image takes the state path (frozen tokens -> Perceiver)."""
    return EncoderConfig(goal_encoder="shared")


@dataclass
class MDTVConfig(MDTConfig):
    """MDT's config with the MDT-V column's sizes and the token-encoder, Perceiver and MAP sections.

    encoder.goal_encoder: "shared" (default) sends the goal image through the frozen token
    encoder and the Perceiver and averages the latents, so it adds no parameters, as the paper's
    frozen CLIP ViT-B/16 (unavailable offline); "resnet" or "clip" use MDT's goal encoders.
    """

    transformer: TransformerConfig = field(default_factory=_mdtv_transformer)
    encoder: EncoderConfig = field(default_factory=_mdtv_encoder)
    token_encoder: TokenEncoderConfig = field(default_factory=TokenEncoderConfig)
    perceiver: PerceiverConfig = field(default_factory=PerceiverConfig)
    map: MAPConfig = field(default_factory=MAPConfig)
    # CLA vector: "map" pools all encoder tokens (paper, default); "token" takes
    # encoder token cla.token_index as MDT does (1 = the first Perceiver latent)
    cla_pooling: str = "map"

    def __post_init__(self) -> None:
        super().__post_init__()  # nests every section, these three included
        check_choice(self, "", "cla_pooling", ("map", "token"))
        check(self.transformer.dim % self.map.n_heads == 0, "map.n_heads", self.map.n_heads,
              f"must divide transformer.dim={self.transformer.dim}")

    @property
    def n_encoder_tokens(self) -> int:
        """Encoder sequence length: goal, Perceiver latents (, proprio)."""
        return 1 + self.perceiver.n_latents + int(self.use_proprio)


def paper_config() -> MDTVConfig:
    """MDT-V as in the paper's CALVIN tables (Tab. hyperparameters, MDT-V column; Tab. MGF)."""
    return MDTVConfig()


def smoke_config() -> MDTVConfig:
    """MDT's smoke preset with a tiny frozen ViT and a 2-layer Perceiver.

    The ViT: 96 px, patch 12 (64 tokens per image), D_tok 128, one block of random frozen
    features. It is recomputed every step, and each block costs about a third of a 32 + 32
    smoke step on 2 cores (measured on a loaded machine), hence one. Transformer, MGF and
    image sizes are MDT smoke's.
    """
    base = mdt_smoke_config()
    shared = {f.name: getattr(base, f.name) for f in fields(MDTConfig)}
    shared["encoder"] = EncoderConfig(
        **{**{f.name: getattr(base.encoder, f.name) for f in fields(EncoderConfig)}, "goal_encoder": "shared"}
    )
    return MDTVConfig(
        **shared,
        token_encoder=TokenEncoderConfig(image_size=96, patch_size=12, dim=128, depth=1, n_heads=4),
        perceiver=PerceiverConfig(depth=2, n_heads=4, dim_head=32),
        map=MAPConfig(n_heads=8),
    )


PRESETS = {"paper": paper_config, "smoke": smoke_config}


class FrozenTokenEncoder(nn.Module):
    """Wraps a frozen token network: resize, re-normalise, run in eval mode without gradients."""

    def __init__(self, net: nn.Module, image_size: int, normalization: str, save_weights: bool) -> None:
        super().__init__()
        self.net = net.eval().requires_grad_(False)
        self.image_size = image_size
        self.dim = int(net.dim)
        clip_mean, clip_std = torch.tensor(IMAGE_MEAN), torch.tensor(IMAGE_STD)
        in_mean, in_std = torch.tensor(IMAGENET_MEAN), torch.tensor(IMAGENET_STD)
        if normalization == "imagenet":
            # CLIP-normalised x -> pixels in [0, 1] -> ImageNet-normalised, as one affine map
            scale, shift = clip_std / in_std, (clip_mean - in_mean) / in_std
        else:  # "authors": ImageNet normalisation applied to the CLIP-normalised values
            scale, shift = 1.0 / in_std, -in_mean / in_std
        self.register_buffer("scale", scale.view(1, 3, 1, 1), persistent=False)
        self.register_buffer("shift", shift.view(1, 3, 1, 1), persistent=False)
        self.save_weights = save_weights
        if not save_weights:
            self.register_state_dict_post_hook(_drop_net_keys)
            self.register_load_state_dict_pre_hook(_fill_net_keys)

    def train(self, mode: bool = True) -> FrozenTokenEncoder:
        """Frozen: the network stays in eval mode whatever the policy's mode."""
        super().train(mode)
        self.net.eval()
        return self

    def digest(self) -> str:
        """sha256 of the frozen network's weights (a token cache's key), computed once."""
        if getattr(self, "_digest", None) is None:
            self._digest = weights_digest(self.net)
        return self._digest

    @torch.no_grad()
    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """CLIP-normalised float (B, 3, H, W) -> tokens (B, N_img, D_tok), no gradient."""
        if images.shape[-1] != self.image_size or images.shape[-2] != self.image_size:
            images = F.interpolate(images, size=(self.image_size, self.image_size), mode="bilinear",
                                   align_corners=False, antialias=True)
        return self.net(images * self.scale + self.shift)


def _drop_net_keys(module: nn.Module, state_dict: dict, prefix: str, local_metadata: dict) -> None:
    """state_dict post-hook: leave the frozen network's weights out of checkpoints."""
    for key in [k for k in state_dict if k.startswith(prefix + "net.")]:
        del state_dict[key]


def _fill_net_keys(
    module: nn.Module, state_dict: dict, prefix: str, local_metadata: dict, strict: bool,
    missing_keys: list, unexpected_keys: list, error_msgs: list,
) -> None:
    """load pre-hook: absent frozen weights keep the values rebuilt from seed or files."""
    for name, value in module.net.state_dict().items():
        state_dict.setdefault(prefix + "net." + name, value)


def build_token_encoder(cfg: TokenEncoderConfig) -> FrozenTokenEncoder:
    """The frozen token encoder that `cfg` names; Voltron's errors say what to install."""
    if cfg.kind == "voltron":
        from models.encoders.voltron import load_voltron

        net: nn.Module = load_voltron(cfg.weights_path)
        got = (net.image_size, net.dim, net.n_tokens)
        want = (cfg.image_size, cfg.dim, cfg.n_tokens)
        if got != want:
            raise ValueError(
                f"token_encoder: Voltron gives (image_size, dim, tokens) = {got}, the config says {want}"
            )
        return FrozenTokenEncoder(net, cfg.image_size, cfg.normalization, save_weights=False)
    net = ViTTokenEncoder(cfg.image_size, cfg.patch_size, cfg.dim, cfg.depth, cfg.n_heads, cfg.mlp_ratio, cfg.seed)
    if cfg.weights_path:
        load_vit_weights(net, cfg.weights_path)
    return FrozenTokenEncoder(net, cfg.image_size, cfg.normalization, cfg.save_weights)


class MDTVPolicy(MDTPolicy):
    """MDT-V: frozen image tokens of both cameras -> Perceiver latents -> MDT encoder-decoder."""

    def __init__(self, cfg: MDTVConfig) -> None:
        if not isinstance(cfg, MDTVConfig):
            raise TypeError(f"MDTVPolicy needs an MDTVConfig, got {type(cfg).__name__}")
        super().__init__(cfg)
        use_map = self.cla is not None and cfg.cla_pooling == "map"
        self.cla_pool = MAPPooling(cfg.transformer.dim, cfg.map.n_heads, cfg.map.mlp_ratio) if use_map else None

    def _build_obs_encoders(self) -> None:
        """Frozen token encoder, Perceiver over all camera tokens, latent -> D projection."""
        c = self.cfg
        self.token_encoder = build_token_encoder(c.token_encoder)
        p, d_tok = c.perceiver, self.token_encoder.dim
        self.perceiver = PerceiverResampler(d_tok, p.depth, p.n_heads, p.dim_head, p.n_latents, p.ff_mult)
        self.latent_proj = nn.Linear(d_tok, c.transformer.dim)  # authors' tok_emb

    def _camera_images(self, images: torch.Tensor, size: int, pad: int) -> torch.Tensor:
        """uint8 (B, H, W, 3) -> CLIP-normalised (B, 3, S, S) at the token encoder's size.

        The random shift acts at the camera's own resolution (authors: before Voltron's resize).
        """
        x = self._image(images, size, pad)
        s = self.token_encoder.image_size
        if x.shape[-1] != s or x.shape[-2] != s:
            if self.training and pad > 0:  # the NCHW input a shifted image always gave: the
                x = x.contiguous()  # antialiased resize rounds differently per memory layout
            x = F.interpolate(x, size=(s, s), mode="bilinear", align_corners=False, antialias=True)
        return x

    def _latents(self, tokens: torch.Tensor) -> torch.Tensor:
        """Frozen tokens (B, N, D_tok) -> state latents (B, L, D)."""
        return self.latent_proj(self.perceiver(tokens))

    def _obs_tokens(self, obs: Observation) -> torch.Tensor:
        """Observation -> state tokens (B, L (+1), D): Perceiver latents over both cameras (, proprio)."""
        c = self.cfg
        if self._obs_cache_active and obs.frozen_static is not None and obs.frozen_gripper is not None:
            dev = self.robot_obs_mean.device
            tok_s, tok_g = (t.to(dev, torch.float32) for t in (obs.frozen_static, obs.frozen_gripper))
        else:
            static = self._camera_images(obs.rgb_static, c.image_size_static, c.aug_shift_static)
            gripper = self._camera_images(obs.rgb_gripper, c.image_size_gripper, c.aug_shift_gripper)
            b = static.shape[0]
            tok = self.token_encoder(torch.cat([static, gripper]))  # one frozen pass for both cameras
            tok_s, tok_g = tok[:b], tok[b:]
        lat = self._latents(torch.cat([tok_s, tok_g], dim=1))  # authors: 2 x 196 -> 3 latents
        if self.proprio_encoder is None:
            return lat
        proprio = self.proprio_encoder(self._norm_robot_obs(obs.robot_obs))[:, None]
        return torch.cat([lat, proprio], dim=1)

    def _goal_image_token(self, images: torch.Tensor) -> torch.Tensor:
        """Goal images uint8 (B, H, W, 3) -> goal tokens (B, 1, D).

        With encoder.goal_encoder="shared": frozen tokens -> Perceiver -> mean of the latents;
        otherwise MDT's goal encoder.
        """
        if self.goal_encoder is not None:
            return super()._goal_image_token(images)
        c = self.cfg
        x = self._camera_images(images, c.image_size_static, c.aug_shift_static)
        vec = self._latents(self.token_encoder(x)).mean(dim=1)
        return self.transformer.embed_goal_image(vec)

    @property
    def _obs_cache_active(self) -> bool:
        """Whether training reads observation tokens from the batch (token_encoder.obs_cache)."""
        return self.cfg.token_encoder.obs_cache == "auto"

    @property
    def goal_cache_active(self) -> bool:
        """Frozen goals: MDT's CLIP, or the shared path through the frozen token encoder."""
        e = self.cfg.encoder
        return e.goal_cache == "auto" and e.goal_encoder in ("clip", "shared")

    def _cached_goal_vector(self, emb: torch.Tensor) -> torch.Tensor:
        """Cached goal tokens (n, N_img, D_tok) -> Perceiver latents' mean (shared); CLIP: as is."""
        if self.cfg.encoder.goal_encoder != "shared":
            return super()._cached_goal_vector(emb)
        return self._latents(emb).mean(dim=1)

    def frozen_embedders(self) -> list[FrozenEmbedder]:
        """Per camera, the frozen token encoder's tokens (goal and/or observations); CLIP goals as MDT."""
        c, te = self.cfg, self.token_encoder
        out = super().frozen_embedders() if c.encoder.goal_encoder == "clip" else []
        shared_goal = self.goal_cache_active and c.encoder.goal_encoder == "shared"
        obs = ("obs",) if self._obs_cache_active else ()
        for camera, size, uses in (("rgb_static", c.image_size_static, (("goal",) if shared_goal else ()) + obs),
                                   ("rgb_gripper", c.image_size_gripper, obs)):
            if not uses:
                continue

            @torch.no_grad()
            def embed(images: torch.Tensor, size: int = size) -> torch.Tensor:
                return te(self._camera_images_eval(images, size))

            fp = {"encoder": f"token_encoder_{c.token_encoder.kind}", "weights_sha256": te.digest(),
                  "version": FROZEN_CACHE_VERSION,
                  "preprocess": {"resize_to": size, "resize": "bilinear-antialias", "normalize": "clip",
                                 "token_resize": [te.image_size, "bilinear-antialias"],
                                 "normalization": c.token_encoder.normalization, "shift": 0},
                  "shape": [c.token_encoder.n_tokens, te.dim]}
            out.append(FrozenEmbedder(camera=camera, uses=uses, embed=embed, fingerprint=fp))
        return out

    def _camera_images_eval(self, images: torch.Tensor, size: int) -> torch.Tensor:
        """`_camera_images` without the shift: what a cached token was computed from."""
        x = self._eval_image(images, size)
        s = self.token_encoder.image_size
        if x.shape[-1] != s or x.shape[-2] != s:
            x = F.interpolate(x, size=(s, s), mode="bilinear", align_corners=False, antialias=True)
        return x

    def _cla_features(self, ctx: torch.Tensor) -> torch.Tensor:
        """Encoder output (B, N, D) -> CLA vector (B, D): MAP over all tokens (paper) or one token."""
        if self.cla_pool is None:
            return super()._cla_features(ctx)
        return self.cla_pool(ctx)


__all__ = [
    "TokenEncoderConfig", "PerceiverConfig", "MAPConfig", "MDTVConfig", "PRESETS", "paper_config",
    "smoke_config", "FrozenTokenEncoder", "build_token_encoder", "MDTVPolicy",
]
