"""MDTPolicy: the Multimodal Diffusion Transformer behind the platform's Policy interface.

Shapes: B batch, T action chunk (10), A action dim (7), N encoder tokens, D model width.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn

from models.diffusion.action_diffusion import (
    sample_actions,
    sample_actions_prepared,
    score_matching_loss,
    training_sigmas,
)
from models.diffusion.edm import edm_c_noise
from models.encoders.clip import CLIPImageEncoder, CLIPTextEncoder, PrecomputedTextEncoder
from models.encoders.goal import GoalImageEncoder
from models.encoders.resnet import ResNet18, preprocess_images
from models.encoders.text import HashedTextEncoder
from models.mdt.cla import CLAHead
from models.mdt.config import MDTConfig
from models.mdt.mgf import build_mgf_head, mgf_part_losses
from models.mdt.transformer import MDTTransformer
from models.metrics import host_floats
from models.policy import (
    CameraProprioPolicy,
    FrozenEmbedder,
    Goal,
    Observation,
    PlayBatch,
    TrainBatch,
    cat_observations,
    part_means,
)

# bump when the preprocessing of cached frozen-encoder inputs changes, so old caches are rebuilt
FROZEN_CACHE_VERSION = 1


class MDTPolicy(CameraProprioPolicy):
    """MDT: ResNet state tokens + goal token -> transformer encoder -> adaLN diffusion decoder."""

    def __init__(self, cfg: MDTConfig) -> None:
        super().__init__(cfg)
        e, t = cfg.encoder, cfg.transformer
        self._build_obs_encoders()
        self.goal_encoder: nn.Module | None = None  # "shared": the static-camera ResNet
        if e.goal_encoder == "resnet":
            self.goal_encoder = GoalImageEncoder(e.goal_dim, e.resnet_base_width, e.pooling,
                                                 channels_last=cfg.fast.channels_last)
        elif e.goal_encoder == "clip":  # frozen, paper Tab. hyperparameters "Goal Image Encoder"
            self.goal_encoder = CLIPImageEncoder(e.clip_vision_path, e.goal_dim)
        # a proprio token is a deviation from the paper (see MDTConfig.use_proprio)
        self.proprio_encoder = nn.Linear(cfg.proprio_dim, t.dim) if cfg.use_proprio else None
        # frozen in every case: CLIP text (paper Tab. hyperparameters "Goal Lang Encoder"), a
        # dataset's precomputed embeddings, or the offline hashed encoder
        self.text_encoder: nn.Module = HashedTextEncoder(e.lang_dim, e.lang_buckets)
        if e.lang_encoder == "clip":
            self.text_encoder = CLIPTextEncoder(e.clip_text_path, e.lang_dim)
        elif e.lang_encoder == "precomputed":
            self.text_encoder = PrecomputedTextEncoder(e.lang_dim)
        self.transformer = MDTTransformer(
            action_dim=cfg.action_dim, action_chunk=cfg.action_chunk,
            n_obs_tokens=cfg.n_encoder_tokens - 1,
            goal_dim=e.goal_dim if self.goal_encoder is not None else t.dim, lang_dim=e.lang_dim,
            dim=t.dim, n_heads=t.n_heads, n_enc_layers=t.n_enc_layers, n_dec_layers=t.n_dec_layers,
            mlp_ratio=t.mlp_ratio, attn_dropout=t.attn_dropout, resid_dropout=t.resid_dropout,
            mlp_dropout=t.mlp_dropout, embed_dropout=t.embed_dropout,
            causal_cross_attention=t.causal_cross_attention, action_pos_emb=t.action_pos_emb,
            adaln_zero_init=t.adaln_zero_init, adaln_modulation=t.adaln_modulation,
            noise_conditioning=t.noise_conditioning, architecture=t.architecture,
        )
        self.mgf = build_mgf_head(t.dim, cfg.mgf)
        self.cla = (CLAHead(cfg.cla.init_temperature, cfg.cla.distributed_negatives)
                    if cfg.cla.enabled else None)

    def _build_obs_encoders(self) -> None:
        """One trainable ResNet-18 per camera (MDT); MDT-V overrides (frozen encoder + Perceiver)."""
        e, t, cl = self.cfg.encoder, self.cfg.transformer, self.cfg.fast.channels_last
        self.static_encoder = ResNet18(t.dim, e.resnet_base_width, e.pooling, channels_last=cl)
        self.gripper_encoder = ResNet18(t.dim, e.resnet_base_width, e.pooling, channels_last=cl)

    # ----- inputs -----------------------------------------------------------------------------

    def _obs_tokens(self, obs: Observation) -> torch.Tensor:
        """Observation -> state tokens (B, N - 1, D): static, gripper (, proprio)."""
        c = self.cfg
        toks = [
            self._net(self.static_encoder)(self._image(obs.rgb_static, c.image_size_static, c.aug_shift_static)),
            self._net(self.gripper_encoder)(self._image(obs.rgb_gripper, c.image_size_gripper, c.aug_shift_gripper)),
        ]
        if self.proprio_encoder is not None:
            toks.append(self.proprio_encoder(self._norm_robot_obs(obs.robot_obs)))
        return torch.stack(toks, dim=1)

    def _goal_image_token(self, images: torch.Tensor) -> torch.Tensor:
        """Goal images uint8 (B, H, W, 3) -> goal tokens (B, 1, D)."""
        x = self._image(images, self.cfg.image_size_static, self.cfg.aug_shift_static)
        enc = self.goal_encoder if self.goal_encoder is not None else self.static_encoder
        return self.transformer.embed_goal_image(self._net(enc)(x))

    def _net(self, module: nn.Module) -> nn.Module:
        """`module` itself, or its torch.compile'd form with fast.compile (frozen CLIP: never)."""
        from models.fastpath import compiled

        if isinstance(module, CLIPImageEncoder):  # transformers' model, no_grad: left eager
            return module
        return compiled(module, module, "forward", self.cfg.fast.compile)

    def _goal_tokens_of(self, parts: list[TrainBatch]) -> torch.Tensor:
        """Goal-image tokens (n, 1, D) of the windows of `parts`, concatenated: from their cached
        frozen-goal embeddings when encoder.goal_cache allows it and every part carries them,
        else encoded from the goal images."""
        embs = [p.goal_embedding for p in parts]
        if self.goal_cache_active and all(e is not None for e in embs):
            emb = torch.cat(embs).to(self.robot_obs_mean.device, torch.float32)
            return self.transformer.embed_goal_image(self._cached_goal_vector(emb))
        return self._goal_image_token(torch.cat([p.goal_rgb_static for p in parts]))

    @property
    def goal_cache_active(self) -> bool:
        """Whether training reads the frozen goal encoder's output from the batch (goal_cache)."""
        return self.cfg.encoder.goal_cache == "auto" and self.cfg.encoder.goal_encoder == "clip"

    def _cached_goal_vector(self, emb: torch.Tensor) -> torch.Tensor:
        """A cached frozen-goal embedding (n, goal_dim) -> the goal vector the goal MLP takes."""
        return emb

    def _eval_image(self, images: torch.Tensor, size: int) -> torch.Tensor:
        """uint8 (B, H, W, 3) -> normalised (B, 3, size, size), never shifted (evaluation's view)."""
        return preprocess_images(images.to(self.robot_obs_mean.device), size)

    def frozen_embedders(self) -> list[FrozenEmbedder]:
        """The frozen CLIP goal encoder, when goal_cache is on (its goals: static-camera frames)."""
        if not self.goal_cache_active:
            return []
        enc, size = self.goal_encoder, self.cfg.image_size_static

        @torch.no_grad()
        def embed(images: torch.Tensor) -> torch.Tensor:
            return enc(self._eval_image(images, size))

        fp = {"encoder": "clip_image", "weights_sha256": enc.digest(), "version": FROZEN_CACHE_VERSION,
              "preprocess": {"resize_to": size, "resize": "bilinear-antialias", "normalize": "clip",
                             "tower_resize": [enc.image_size, "bicubic"], "shift": 0},
              "shape": [enc.dim]}
        return [FrozenEmbedder(camera="rgb_static", uses=("goal",), embed=embed, fingerprint=fp)]

    def _goal_lang_token(self, texts: list[str]) -> torch.Tensor:
        """B instructions -> goal tokens (B, 1, D)."""
        return self.transformer.embed_goal_lang(self.text_encoder(texts).to(self.robot_obs_mean.device))

    def _goal_token(self, goal: Goal) -> torch.Tensor:
        """A Goal (language or image) -> goal tokens (B, 1, D)."""
        if goal.lang is not None:
            return self._goal_lang_token(goal.lang)
        return self._goal_image_token(goal.rgb_static)

    # ----- training ---------------------------------------------------------------------------

    def _encode_windows(
        self, parts: list[TrainBatch], use_cla: bool, c_noise: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Encoder outputs for [vis (image goal), lang (language goal)] windows (n_all, N, D), and
        for CLA the lang windows with their image goal (n_lang, N, D) or None.

        fuse_batches: one ResNet pass and one encoder pass over all windows concatenated (exact:
        GroupNorm and attention are per sample). Otherwise each part runs on its own and the CLA
        pass re-encodes the observations, as the authors' training_step does.
        c_noise (n_all,) is needed by the noise-token ablation only; the CLA pass of a lang
        window reuses that window's noise level.
        """
        vis, lang = parts[0], (parts[1] if len(parts) > 1 else None)
        n_vis = vis.actions.shape[0]
        c_vis, c_lang = (None, None) if c_noise is None else (c_noise[:n_vis], c_noise[n_vis:])
        if not self.cfg.fuse_batches:
            enc = self.transformer.encode
            ctxs = [enc(self._goal_tokens_of([vis]), self._obs_tokens(vis.obs), c_vis)]
            ctx_cla = None
            if lang is not None:
                ctxs.append(enc(self._goal_lang_token(lang.lang), self._obs_tokens(lang.obs), c_lang))
                if use_cla:
                    ctx_cla = enc(self._goal_tokens_of([lang]), self._obs_tokens(lang.obs), c_lang)
            return torch.cat(ctxs), ctx_cla
        obs_tok = self._obs_tokens(cat_observations([p.obs for p in parts]))  # (n_all, N-1, D)
        img_goal = self._goal_tokens_of([vis] + ([lang] if use_cla else []))
        goals, enc_obs = [img_goal[:n_vis]], [obs_tok]
        if lang is not None:
            goals.append(self._goal_lang_token(lang.lang))
        if use_cla:  # CLA's second encoder pass: lang windows with their image goal
            goals.append(img_goal[n_vis:])
            enc_obs.append(obs_tok[n_vis:])
        c_all = None if c_noise is None else torch.cat([c_noise] + ([c_lang] if use_cla else []))
        ctx_all = self.transformer.encode(torch.cat(goals), torch.cat(enc_obs), c_all)
        n_all = obs_tok.shape[0]
        return ctx_all[:n_all], (ctx_all[n_all:] if use_cla else None)

    def compute_loss(self, batch: PlayBatch) -> tuple[torch.Tensor, dict[str, float]]:
        """Paper Eq. (L_MDT) = L_SM + alpha L_MGF + beta L_CLA, averaged over the batches present.

        As in the authors' training_step: per batch (vis: image goals, lang: language goals)
        L_SM + alpha L_MGF, CLA added for lang only, the sum divided by the number of batches.
        With fuse_batches all parts share one ResNet pass and one transformer-encoder pass.
        """
        c = self.cfg
        parts = batch.parts()
        sizes = [p.actions.shape[0] for p in parts]
        n_vis, n_all = sizes[0], sum(sizes)
        use_cla = self.cla is not None and batch.lang is not None
        device = self.robot_obs_mean.device

        sigma = training_sigmas(c.diffusion, n_all, device)
        # noise-token ablation: the encoder sees each window's sigma; its output then also feeds
        # MGF and CLA (the noise token is last, so CLA's token_index keeps its meaning)
        c_noise = edm_c_noise(sigma) if self.transformer.encoder_needs_noise else None
        ctx, ctx_cla = self._encode_windows(parts, use_cla, c_noise)  # (n_all, N, D), (n_lang, N, D) | None

        logs: dict[str, torch.Tensor] = {}
        if c.action_free:  # action-free pretraining: no actions, so no L_SM (MGF + CLA only)
            total = ctx.new_zeros(())
        else:
            actions = self._norm_actions(torch.cat([p.actions for p in parts]).to(device, torch.float32))
            decode = self._net_method(self.transformer, "decode")
            sm = score_matching_loss(c.diffusion, lambda x_in, c_noise: decode(x_in, c_noise, ctx), actions, sigma)
            sm_parts = part_means(sm, sizes)
            total = sm_parts.sum()
            logs["loss_sm"] = sm_parts.mean()

        if self.mgf is not None:
            mgf_parts = mgf_part_losses(self.mgf, ctx, parts, c.mgf.image_size)
            total = total + c.mgf.weight * mgf_parts.sum()
            logs["loss_mgf"] = mgf_parts.mean()
        if use_cla:
            cla = self.cla(self._cla_features(ctx_cla), self._cla_features(ctx[n_vis:]))
            total = total + c.cla.weight * cla
            logs["loss_cla"] = cla
        total = total / len(parts)
        logs["loss"] = total
        return total, host_floats(logs)

    def _net_method(self, module: nn.Module, name: str) -> Callable:
        """module.<name>, torch.compile'd with fast.compile."""
        from models.fastpath import compiled

        return compiled(getattr(module, name), module, name, self.cfg.fast.compile)

    def _cla_features(self, ctx: torch.Tensor) -> torch.Tensor:
        """Encoder output (B, N, D) -> CLA vector (B, D): the static-camera token (paper)."""
        return ctx[:, self.cfg.cla.token_index]

    # ----- inference --------------------------------------------------------------------------

    @torch.no_grad()
    def predict_actions(
        self, obs: Observation, goal: Goal, noise: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Sampled action chunks (B, T, A) in the dataset's units (sampled in the normalised
        space, clamped there to [-1, 1] unless MEAN_STD); `noise` (B, T, A) ~ N(0, I) fixes the start.

        Sampler, schedule, steps and sigma range come from cfg.diffusion (default: 10 DDIM
        steps on the exponential schedule, paper Tab. hyperparameters). The encoder sees neither
        sigma nor actions, so it runs once per chunk and the sampler runs the decoder only;
        cache_encoder=False re-runs it every step (authors' code), as does the noise-token
        ablation (transformer.noise_conditioning="token"), whose encoder sees sigma. The
        cfg.fast switches (precomputed conditioning, CUDA graphs, bf16) change only the speed.
        """
        from models.fastpath import inference_autocast

        with inference_autocast(self.cfg.fast, self.robot_obs_mean.device):
            obs_tok = self._obs_tokens(obs)
            goal_tok = self._goal_token(goal)
            noise = self._start_noise(noise, obs_tok.shape[0])
            out = self._sample(goal_tok, obs_tok, noise).float()
        return self._unnorm_actions(out)

    def _sample(self, goal_tok: torch.Tensor, obs_tok: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """The sampling loop from the goal and state tokens: plain, precomputed or graph-replayed."""
        tf = self.transformer
        if self.cfg.cache_encoder and not tf.encoder_needs_noise:
            if self.cfg.fast.precompute and not self.training:  # folded attention has no dropout
                return self._sample_prepared(goal_tok, obs_tok, noise)
            context = tf.encode(goal_tok, obs_tok)

            def net(x_in: torch.Tensor, c_noise: torch.Tensor) -> torch.Tensor:
                return tf.decode(x_in, c_noise, context)
        else:  # the noise-token ablation's encoder depends on sigma: re-run it every step

            def net(x_in: torch.Tensor, c_noise: torch.Tensor) -> torch.Tensor:
                return tf.decode(x_in, c_noise, tf.encode(goal_tok, obs_tok, c_noise))

        return sample_actions(self.cfg.diffusion, net, noise, clip=self.clip_actions)

    def _sample_prepared(self, goal_tok: torch.Tensor, obs_tok: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """The encoder once, then the decoder with its per-chunk work done once (fast.precompute),
        both through oneDNN-packed large linears where fast.packed_linear applies."""
        from models.fastpath import graphed_sample, packed_linears, packs_linears, prepared_net

        fast = self.cfg.fast
        tf = packed_linears(self.transformer) if packs_linears(fast, obs_tok) else self.transformer
        context = tf.encode(goal_tok, obs_tok)
        if fast.cuda_graphs and context.is_cuda and self.clip_actions:  # the graph clamps
            return graphed_sample(self, context, noise)
        return sample_actions_prepared(self.cfg.diffusion, prepared_net(tf, context, fast.compile), noise,
                                       clip=self.clip_actions)

    def reset(self) -> None:
        """No per-episode state: instruction embeddings are deterministic and stay cached."""

    def set_lang_embeddings(self, texts: list[str], embeddings: torch.Tensor) -> None:
        """Give encoder.lang_encoder='precomputed' its table: K sentences, (K, lang_dim) or (K, 1, lang_dim)."""
        if not isinstance(self.text_encoder, PrecomputedTextEncoder):
            raise ValueError(
                f"set_lang_embeddings needs encoder.lang_encoder='precomputed', "
                f"got {self.cfg.encoder.lang_encoder!r}"
            )
        self.text_encoder.set_embeddings(texts, embeddings)


__all__ = ["MDTPolicy"]
