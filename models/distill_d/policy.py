"""DistillDPolicy: the 1-D conv U-Net diffusion policy (Chi et al. 2023; Ha et al. 2023).

Shapes: B batch, T action chunk (8), A action dim (7), C global condition width.
Two ResNet-18s embed the static and gripper images; the goal (image or language) embedding is
concatenated to them, and the vector FiLM-conditions every U-Net block. Trained and sampled
with MDT's EDM loss, log-logistic noise density, exponential sigmas and DDIM (paper Tab.
Distill-D: "the hyperparameters for Distill-D and MDT regarding diffusion are the same").
"""

from __future__ import annotations

import torch
from torch import nn

from models.diffusion.action_diffusion import sample_actions, score_matching_loss, training_sigmas
from models.distill_d.config import DistillDConfig
from models.distill_d.unet import ConditionalUnet1D
from models.encoders.goal import GoalImageEncoder
from models.encoders.resnet import ResNet18
from models.encoders.text import HashedTextEncoder
from models.metrics import host_floats
from models.policy import (
    CameraProprioPolicy,
    Goal,
    Observation,
    PlayBatch,
    cat_observations,
    part_means,
)


class DistillDPolicy(CameraProprioPolicy):
    """Distill-D: [ResNet features, goal embedding (, proprio)] --FiLM--> U-Net denoiser."""

    def __init__(self, cfg: DistillDConfig) -> None:
        super().__init__(cfg)
        e, u = cfg.encoder, cfg.unet
        self.static_encoder = ResNet18(cfg.obs_feature_dim, e.resnet_base_width, e.pooling)
        self.gripper_encoder = ResNet18(cfg.obs_feature_dim, e.resnet_base_width, e.pooling)
        # the trainable goal ResNet stands in for frozen CLIP ViT-B/16 (no downloads), as in MDT
        self.goal_encoder = (
            GoalImageEncoder(e.goal_dim, e.resnet_base_width, e.pooling) if e.goal_encoder == "resnet" else None
        )
        self.goal_shared_proj = nn.Linear(cfg.obs_feature_dim, e.goal_dim) if self.goal_encoder is None else None
        self.text_encoder = HashedTextEncoder(e.lang_dim, e.lang_buckets)
        # Note: Distill-D feeds CLIP text features directly (shared space with CLIP image). The
        # hashed text vectors share no space with the goal ResNet, so one linear map aligns them.
        self.lang_proj = nn.Linear(e.lang_dim, e.goal_dim)
        self.unet = ConditionalUnet1D(
            cfg.action_dim, cfg.global_cond_dim, u.down_dims, u.step_embed_dim, u.kernel_size,
            u.n_groups, u.cond_predict_scale,
        )

    # ----- inputs -----------------------------------------------------------------------------

    def _obs_features(self, obs: Observation) -> torch.Tensor:
        """Observation -> (B, 2 F [+ 15]): static, gripper features (, normalised proprio)."""
        c = self.cfg
        feats = [
            self.static_encoder(self._image(obs.rgb_static, c.image_size_static, c.aug_shift_static)),
            self.gripper_encoder(self._image(obs.rgb_gripper, c.image_size_gripper, c.aug_shift_gripper)),
        ]
        if c.use_proprio:
            feats.append(self._norm_robot_obs(obs.robot_obs))
        return torch.cat(feats, dim=-1)

    def _goal_image(self, images: torch.Tensor) -> torch.Tensor:
        """Goal images uint8 (B, H, W, 3) -> goal embeddings (B, goal_dim)."""
        x = self._image(images, self.cfg.image_size_static, self.cfg.aug_shift_static)
        if self.goal_encoder is not None:
            return self.goal_encoder(x)
        return self.goal_shared_proj(self.static_encoder(x))

    def _goal_lang(self, texts: list[str]) -> torch.Tensor:
        """B instructions -> goal embeddings (B, goal_dim)."""
        return self.lang_proj(self.text_encoder(texts).to(self.robot_obs_mean.device))

    def _cond(self, obs_feat: torch.Tensor, goal_emb: torch.Tensor) -> torch.Tensor:
        """Global FiLM condition (B, C): [static, gripper, goal (, proprio)] in that order."""
        f = 2 * self.cfg.obs_feature_dim
        return torch.cat([obs_feat[:, :f], goal_emb, obs_feat[:, f:]], dim=-1)

    # ----- training ---------------------------------------------------------------------------

    def compute_loss(self, batch: PlayBatch) -> tuple[torch.Tensor, dict[str, float]]:
        """EDM score-matching loss (paper Eq. SM loss) per batch present, averaged over batches."""
        d = self.cfg.diffusion
        parts = batch.parts()
        sizes = [p.actions.shape[0] for p in parts]
        device = self.robot_obs_mean.device
        obs_feat = self._obs_features(cat_observations([p.obs for p in parts]))  # one ResNet pass
        goals = [self._goal_image(batch.vis.goal_rgb_static)]
        if batch.lang is not None:
            goals.append(self._goal_lang(batch.lang.lang))
        cond = self._cond(obs_feat, torch.cat(goals))
        actions = self._norm_actions(torch.cat([p.actions for p in parts]).to(device, torch.float32))
        sigma = training_sigmas(d, sum(sizes), device)
        sm = score_matching_loss(d, lambda x_in, c_noise: self.unet(x_in, c_noise, cond), actions, sigma)
        sm_parts = part_means(sm, sizes)
        total = sm_parts.sum() / len(parts)
        return total, host_floats({"loss_sm": sm_parts.mean(), "loss": total})

    # ----- inference --------------------------------------------------------------------------

    @torch.no_grad()
    def predict_actions(
        self, obs: Observation, goal: Goal, noise: torch.Tensor | None = None
    ) -> torch.Tensor:
        """DDIM action chunks (B, T, A) in the dataset's units; `noise` (B, T, A) ~ N(0, I) fixes
        the start.

        The condition vector is computed once per chunk; the sampling steps run the U-Net only.
        """
        obs_feat = self._obs_features(obs)
        goal_emb = self._goal_lang(goal.lang) if goal.lang is not None else self._goal_image(goal.rgb_static)
        cond = self._cond(obs_feat, goal_emb)
        noise = self._start_noise(noise, cond.shape[0])
        # the sampler, schedule and sigma range of cfg.diffusion, as for MDT (default DDIM)
        out = sample_actions(self.cfg.diffusion, lambda x_in, c_noise: self.unet(x_in, c_noise, cond), noise,
                             clip=self.clip_actions)
        return self._unnorm_actions(out)

    def reset(self) -> None:
        """No per-episode state."""


__all__ = ["DistillDPolicy"]
