"""MTACTPolicy: the multi-task action-chunking transformer (CVAE) behind the Policy interface.

Shapes: B batch, T action chunk (10), A action dim (7), N encoder tokens, D model width,
Z latent dim (32). Training: z ~ q(z | actions) (reparameterised), L1 reconstruction +
beta KL (ACT, Zhao et al. 2023; beta 50 from the paper's table). Inference: z = prior mean 0.
"""

from __future__ import annotations

import torch
from torch import nn

from models.encoders.goal import GoalImageEncoder
from models.encoders.text import HashedTextEncoder
from models.mdt.mgf import build_mgf_head, mgf_part_losses
from models.mdt.transformer import goal_mlp
from models.metrics import host_floats
from models.mt_act.config import MTACTConfig
from models.mt_act.network import (
    ACTTransformer,
    CVAEEncoder,
    PooledTokens,
    ResNetTokens,
    feature_map_side,
    kl_divergence,
)
from models.policy import (
    CameraProprioPolicy,
    Goal,
    Observation,
    PlayBatch,
    cat_observations,
    part_means,
)
from models.sharding import per_sample


class MTACTPolicy(CameraProprioPolicy):
    """MT-ACT: plain ResNet-18 image tokens + goal token + z -> encoder -> T action queries."""

    def __init__(self, cfg: MTACTConfig) -> None:
        super().__init__(cfg)
        e, t, v = cfg.encoder, cfg.transformer, cfg.cvae
        # plain ResNets, not FiLM (paper appendix, Baseline Implementations: MT-ACT)
        if t.image_tokens == "feature_map":
            self.static_encoder: nn.Module = ResNetTokens(t.dim, e.resnet_base_width)
            self.gripper_encoder: nn.Module = ResNetTokens(t.dim, e.resnet_base_width)
            n_img = feature_map_side(cfg.image_size_static) ** 2 + feature_map_side(cfg.image_size_gripper) ** 2
        else:
            self.static_encoder = PooledTokens(t.dim, e.resnet_base_width, e.pooling)
            self.gripper_encoder = PooledTokens(t.dim, e.resnet_base_width, e.pooling)
            n_img = 2
        self.goal_encoder = (
            GoalImageEncoder(e.goal_dim, e.resnet_base_width, e.pooling) if e.goal_encoder == "resnet" else None
        )
        self.text_encoder = HashedTextEncoder(e.lang_dim, e.lang_buckets)
        self.goal_img_mlp = goal_mlp(e.goal_dim if self.goal_encoder is not None else t.dim, t.dim)
        self.goal_lang_mlp = goal_mlp(e.lang_dim, t.dim)
        self.proprio_encoder = nn.Linear(cfg.proprio_dim, t.dim) if cfg.use_proprio else None
        self.latent_in = nn.Linear(v.latent_dim, t.dim)
        self.cvae = CVAEEncoder(
            cfg.action_dim, cfg.action_chunk, v.latent_dim, v.dim, v.n_layers, v.n_heads, v.mlp_ratio,
            cfg.proprio_dim if cfg.use_proprio else None,
        )
        self.n_tokens = 2 + int(cfg.use_proprio) + n_img  # z, goal (, proprio), image tokens
        self.transformer = ACTTransformer(
            cfg.action_dim, cfg.action_chunk, self.n_tokens, t.dim, t.n_heads, t.n_enc_layers,
            t.n_dec_layers, t.ff_dim, t.attn_dropout, t.resid_dropout, t.mlp_dropout,
        )
        # MT-ACT + L_MGF (paper Tab. MT-ACT ablations): MDT's head on MT-ACT's encoder output
        self.mgf = build_mgf_head(t.dim, cfg.mgf)

    # ----- inputs -----------------------------------------------------------------------------

    def _state_tokens(self, obs: Observation) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Observation -> ((B, [proprio +] M, D) state tokens, normalised proprio (B, 15) or None)."""
        c = self.cfg
        static = self.static_encoder(self._image(obs.rgb_static, c.image_size_static, c.aug_shift_static))
        gripper = self.gripper_encoder(self._image(obs.rgb_gripper, c.image_size_gripper, c.aug_shift_gripper))
        toks, proprio = [static, gripper], None
        if self.proprio_encoder is not None:
            proprio = self._norm_robot_obs(obs.robot_obs)
            toks.insert(0, self.proprio_encoder(proprio)[:, None])
        return torch.cat(toks, dim=1), proprio

    def _goal_image_token(self, images: torch.Tensor) -> torch.Tensor:
        """Goal images uint8 (B, H, W, 3) -> goal tokens (B, 1, D)."""
        x = self._image(images, self.cfg.image_size_static, self.cfg.aug_shift_static)
        if self.goal_encoder is not None:
            vec = self.goal_encoder(x)
        else:  # "shared": the static-camera encoder, its tokens averaged to one vector
            vec = self.static_encoder(x).mean(1)
        return self.goal_img_mlp(vec)[:, None]

    def _goal_lang_token(self, texts: list[str]) -> torch.Tensor:
        """B instructions -> goal tokens (B, 1, D)."""
        return self.goal_lang_mlp(self.text_encoder(texts).to(self.robot_obs_mean.device))[:, None]

    def _encode(self, z: torch.Tensor, goal_tok: torch.Tensor, state_tok: torch.Tensor) -> torch.Tensor:
        """z (B, Z), goal (B, 1, D), state (B, N - 2, D) -> encoder output (B, N, D)."""
        return self.transformer.encode(torch.cat([self.latent_in(z)[:, None], goal_tok, state_tok], dim=1))

    # ----- training ---------------------------------------------------------------------------

    def compute_loss(self, batch: PlayBatch) -> tuple[torch.Tensor, dict[str, float]]:
        """Per batch present (vis: image goals, lang: language goals) L1 + beta KL (+ alpha L_MGF),
        averaged over the batches, as MDT averages its losses; one ResNet and encoder pass."""
        c = self.cfg
        parts = batch.parts()
        sizes = [p.actions.shape[0] for p in parts]
        device = self.robot_obs_mean.device
        state_tok, proprio = self._state_tokens(cat_observations([p.obs for p in parts]))
        goals = [self._goal_image_token(batch.vis.goal_rgb_static)]
        if batch.lang is not None:
            goals.append(self._goal_lang_token(batch.lang.lang))
        actions = self._norm_actions(torch.cat([p.actions for p in parts]).to(device, torch.float32))

        mu, logvar = self.cvae(actions, proprio)
        eps = per_sample(lambda k, gen: torch.randn_like(mu) if gen is None else
                         torch.randn((k, *mu.shape[1:]), generator=gen, device=mu.device, dtype=mu.dtype),
                         mu.shape[0], mu.device)
        z = mu + torch.exp(0.5 * logvar) * eps  # reparameterisation
        memory = self._encode(z, torch.cat(goals), state_tok)
        pred = self.transformer.decode(memory)
        l1 = (pred - actions).abs().flatten(1).mean(1)  # (n,)
        kl = kl_divergence(mu, logvar)  # (n,)
        l1_parts = part_means(l1, sizes)
        kl_parts = part_means(kl, sizes)
        total = (l1_parts + c.cvae.kl_weight * kl_parts).sum()
        logs: dict[str, torch.Tensor] = {"loss_l1": l1_parts.mean(), "loss_kl": kl_parts.mean()}
        if self.mgf is not None:
            mgf_parts = mgf_part_losses(self.mgf, memory, parts, c.mgf.image_size)
            total = total + c.mgf.weight * mgf_parts.sum()
            logs["loss_mgf"] = mgf_parts.mean()
        total = total / len(parts)
        logs["loss"] = total
        return total, host_floats(logs)

    # ----- inference --------------------------------------------------------------------------

    @torch.no_grad()
    def predict_actions(
        self, obs: Observation, goal: Goal, noise: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Action chunks (B, T, A) in the dataset's units with z = prior mean (clamped to [-1, 1]
        in the normalised space unless MEAN_STD); `noise` is unused (deterministic)."""
        state_tok, _ = self._state_tokens(obs)
        if goal.lang is not None:
            goal_tok = self._goal_lang_token(goal.lang)
        else:
            goal_tok = self._goal_image_token(goal.rgb_static)
        z = torch.zeros(state_tok.shape[0], self.cfg.cvae.latent_dim, device=state_tok.device)
        out = self.transformer.decode(self._encode(z, goal_tok, state_tok))
        return self._unnorm_actions(out.clamp(-1.0, 1.0) if self.clip_actions else out)

    def reset(self) -> None:
        """No per-episode state."""


__all__ = ["MTACTPolicy"]
