"""MDT score network: a goal/state transformer encoder and an adaLN action-denoising decoder.

Two ablations of the paper (Sec. Transformer Architecture, App. Fig. transformer ablations) are
switches of the same network:
- noise_conditioning="token": the noise embedding is one more encoder input token and the
  decoder blocks have no adaLN (paper "MDT-V Abl. 1");
- architecture="encoder_free": Chi et al.'s diffusion transformer; goal, state (and noise)
  tokens go straight into the decoder's cross-attention (paper "MDT-V Abl. 2").

Shapes: B batch, N encoder tokens ([goal, static, gripper (, proprio)]), T action tokens,
D model width, A action dim. With noise_conditioning="token" the context has N + 1 tokens,
the noise token last, so token i < N means the same thing in every variant.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn


def sinusoidal_embedding(x: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """Sinusoidal features of scalars x (B,) -> (B, dim) (the noise embedding's first stage)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=x.device, dtype=torch.float32) / half)
    args = x.float()[:, None] * freqs[None]
    emb = torch.cat([torch.sin(args), torch.cos(args)], dim=-1)
    return F.pad(emb, (0, dim % 2))


def goal_mlp(in_dim: int, dim: int) -> nn.Sequential:
    """Goal vector (B, in_dim) -> goal token (B, dim): in -> 2D -> D with GELU (authors' form)."""
    return nn.Sequential(nn.Linear(in_dim, 2 * dim), nn.GELU(), nn.Linear(2 * dim, dim))


class Attention(nn.Module):
    """Multi-head (self or cross) attention over F.scaled_dot_product_attention."""

    def __init__(
        self, dim: int, n_heads: int, attn_dropout: float = 0.0, resid_dropout: float = 0.0,
        causal: bool = False, cross: bool = False,
    ) -> None:
        super().__init__()
        self.n_heads = n_heads
        self.causal = causal
        self.cross = cross
        self.attn_dropout = attn_dropout
        if cross:
            self.q = nn.Linear(dim, dim)
            self.kv = nn.Linear(dim, 2 * dim)
        else:
            self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim, bias=False)  # authors: qkv with bias, output without
        self.drop = nn.Dropout(resid_dropout)

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        """(B, L, D) -> (B, H, L, D / H)."""
        b, n, d = x.shape
        return x.view(b, n, self.n_heads, d // self.n_heads).transpose(1, 2)

    def forward(self, x: torch.Tensor, context: torch.Tensor | None = None) -> torch.Tensor:
        """x (B, L, D), context (B, S, D) for cross-attention -> (B, L, D)."""
        if self.cross:
            return self.attend(x, *self.context_kv(context))
        q, k, v = self.qkv(x).chunk(3, dim=-1)
        return self._attend_heads(x, self._heads(q), self._heads(k), self._heads(v))

    def context_kv(self, context: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Cross-attention keys and values of a context (B, S, D) -> 2 x (B, H, S, D / H).

        A sampler's context is fixed over its steps, so the fast path computes them once per chunk.
        """
        k, v = self.kv(context).chunk(2, dim=-1)
        return self._heads(k), self._heads(v)

    def attend(self, x: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """Cross-attention of queries x (B, L, D) to precomputed heads k, v (B, H, S, D / H)."""
        return self._attend_heads(x, self._heads(self.q(x)), k, v)

    def fold_context(self, context: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Cross-attention to a fixed context (B, S, D) with the query projection folded into the
        keys and the output projection into the values, once per chunk.

        Per head h: scores = (x Wq_h^T + bq_h) k_h^T / sqrt(d) = x M_h + c_h and out =
        sum_h A_h (v_h Wp_h^T), so a step reads M (B, D, H S), c (B, 1, H S) and
        V' (B, H S, D) instead of the q and output projections' D x D weights each (the same
        function; the sum runs in another order). Inference only: no attention dropout.
        """
        k, v = self.context_kv(context)  # (B, H, S, d)
        b, h, _, d = k.shape
        dim = h * d
        scale = 1.0 / math.sqrt(d)
        m = torch.einsum("hdD,bhsd->bDhs", self.q.weight.view(h, d, dim), k).reshape(b, dim, -1) * scale
        c = torch.einsum("hd,bhsd->bhs", self.q.bias.view(h, d), k).reshape(b, 1, -1) * scale
        vp = torch.einsum("bhsd,Dhd->bhsD", v, self.proj.weight.view(dim, h, d)).reshape(b, -1, dim)
        return m, c, vp

    def attend_folded(self, x: torch.Tensor, m: torch.Tensor, c: torch.Tensor, vp: torch.Tensor) -> torch.Tensor:
        """Cross-attention of x (B, L, D) to a context folded by `fold_context` -> (B, L, D)."""
        b, n, _ = x.shape
        scores = torch.baddbmm(c, x, m).view(b, n, self.n_heads, -1)  # (B, L, H, S)
        if self.causal:  # SDPA's is_causal with L != S: query i sees keys 0 .. i (top-left)
            s = scores.shape[-1]
            keep = torch.ones(n, s, dtype=torch.bool, device=x.device).tril()
            scores = scores.masked_fill(~keep[None, :, None, :], float("-inf"))
        return self.drop(torch.bmm(scores.softmax(-1).reshape(b, n, -1), vp))

    def _attend_heads(self, x: torch.Tensor, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """SDPA over heads, merged back to x's shape, projected (B, L, D)."""
        # is_causal with L != S is SDPA's top-left-aligned mask: the authors' cross-attn quirk
        y = F.scaled_dot_product_attention(
            q, k, v, dropout_p=self.attn_dropout if self.training else 0.0, is_causal=self.causal,
        )
        y = y.transpose(1, 2).reshape(x.shape)
        return self.drop(self.proj(y))


class MLP(nn.Module):
    """Linear -> GELU -> Linear -> Dropout (no bias, as the authors' blocks)."""

    def __init__(self, dim: int, ratio: int = 4, dropout: float = 0.0, bias: bool = False) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, ratio * dim, bias=bias)
        self.fc2 = nn.Linear(ratio * dim, dim, bias=bias)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, L, D) -> (B, L, D)."""
        return self.drop(self.fc2(F.gelu(self.fc1(x))))


class Block(nn.Module):
    """Pre-LN transformer block: x + attn(LN x); x + mlp(LN x)."""

    def __init__(
        self, dim: int, n_heads: int, mlp_ratio: int = 4, attn_dropout: float = 0.0,
        resid_dropout: float = 0.0, mlp_dropout: float = 0.0, causal: bool = False, mlp_bias: bool = False,
    ) -> None:
        super().__init__()
        self.ln1 = nn.LayerNorm(dim)
        self.attn = Attention(dim, n_heads, attn_dropout, resid_dropout, causal=causal)
        self.ln2 = nn.LayerNorm(dim)
        self.mlp = MLP(dim, mlp_ratio, mlp_dropout, bias=mlp_bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, L, D) -> (B, L, D)."""
        x = x + self.attn(self.ln1(x))
        return x + self.mlp(self.ln2(x))


def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor, form: str) -> torch.Tensor:
    """adaLN modulation of x (B, L, D) by shift, scale (B, 1, D): DiT or the authors' form."""
    if form == "dit":
        return x * (1 + scale) + shift  # DiT (paper cites Peebles & Xie): identity at scale 0
    return shift + x * scale  # authors' code (docs/reference_impl.md, "adaLN modulation form")


class DecoderBlock(nn.Module):
    """Causal self-attention (adaLN) -> cross-attention to the encoder -> MLP (adaLN).

    adaln=False drops the modulation (plain pre-LN block) for the noise-token ablation.
    """

    def __init__(
        self, dim: int, n_heads: int, mlp_ratio: int = 4, attn_dropout: float = 0.0,
        resid_dropout: float = 0.0, mlp_dropout: float = 0.0, causal_cross_attention: bool = False,
        modulation: str = "dit", adaln: bool = True,
    ) -> None:
        super().__init__()
        self.modulation = modulation
        self.ln1 = nn.LayerNorm(dim)
        self.self_attn = Attention(dim, n_heads, attn_dropout, resid_dropout, causal=True)
        self.ln2 = nn.LayerNorm(dim)
        self.cross_attn = Attention(
            dim, n_heads, attn_dropout, resid_dropout, causal=causal_cross_attention, cross=True
        )
        self.ln3 = nn.LayerNorm(dim)
        self.mlp = MLP(dim, mlp_ratio, mlp_dropout)
        # paper: AdaLN on sigma
        self.adaln = nn.Sequential(nn.SiLU(), nn.Linear(dim, 6 * dim)) if adaln else None

    def forward(
        self, x: torch.Tensor, context: torch.Tensor, cond: torch.Tensor | None = None
    ) -> torch.Tensor:
        """x (B, T, D), context (B, N, D), cond (B, D) noise embedding (adaLN only) -> (B, T, D)."""
        return self._run(x, lambda y: self.cross_attn(y, context), self.modulations(cond))

    def modulations(self, cond: torch.Tensor | None) -> tuple[torch.Tensor, ...] | None:
        """adaLN shift, scale and gate pairs (6 x (B, 1, D)) of a noise embedding cond (B, D)."""
        if self.adaln is None:
            return None
        return self.adaln(cond)[:, None].chunk(6, dim=-1)

    def forward_prepared(
        self, x: torch.Tensor, folded: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
        mods: tuple[torch.Tensor, ...] | None,
    ) -> torch.Tensor:
        """`forward` with the context folded into the cross-attention (Attention.fold_context)
        and the adaLN modulations already computed."""
        return self._run(x, lambda y: self.cross_attn.attend_folded(y, *folded), mods)

    def _run(
        self, x: torch.Tensor, cross: Callable[[torch.Tensor], torch.Tensor], mods: tuple[torch.Tensor, ...] | None
    ) -> torch.Tensor:
        """The block around its cross-attention `cross` (B, T, D) -> (B, T, D)."""
        if mods is None:
            x = x + self.self_attn(self.ln1(x))
            x = x + cross(self.ln2(x))
            return x + self.mlp(self.ln3(x))
        sh1, sc1, g1, sh2, sc2, g2 = mods
        x = x + g1 * self.self_attn(modulate(self.ln1(x), sh1, sc1, self.modulation))
        x = x + cross(self.ln2(x))
        return x + g2 * self.mlp(modulate(self.ln3(x), sh2, sc2, self.modulation))


class MDTTransformer(nn.Module):
    """Encoder over [goal, state tokens]; decoder denoising T action tokens conditioned on it."""

    def __init__(
        self,
        action_dim: int = 7,
        action_chunk: int = 10,
        n_obs_tokens: int = 2,
        goal_dim: int = 512,
        lang_dim: int = 512,
        dim: int = 512,
        n_heads: int = 8,
        n_enc_layers: int = 4,
        n_dec_layers: int = 6,
        mlp_ratio: int = 4,
        attn_dropout: float = 0.3,
        resid_dropout: float = 0.1,
        mlp_dropout: float = 0.05,
        embed_dropout: float = 0.0,
        causal_cross_attention: bool = False,
        action_pos_emb: bool = True,
        adaln_zero_init: bool = True,
        adaln_modulation: str = "dit",
        noise_conditioning: str = "adaln",
        architecture: str = "encoder_decoder",
    ) -> None:
        super().__init__()
        if noise_conditioning not in ("adaln", "token"):
            raise ValueError(f"noise_conditioning={noise_conditioning!r}: must be 'adaln' or 'token'")
        if architecture not in ("encoder_decoder", "encoder_free"):
            raise ValueError(f"architecture={architecture!r}: must be 'encoder_decoder' or 'encoder_free'")
        self.dim = dim
        self.noise_conditioning = noise_conditioning
        self.architecture = architecture
        n_ctx = 1 + n_obs_tokens + int(noise_conditioning == "token")
        # one goal token MLP per goal modality (authors: 512 -> 2D -> D)
        self.goal_img_mlp = goal_mlp(goal_dim, dim)
        self.goal_lang_mlp = goal_mlp(lang_dim, dim)
        self.enc_pos = nn.Parameter(torch.zeros(1, n_ctx, dim))
        self.enc_drop = nn.Dropout(embed_dropout)
        if architecture == "encoder_decoder":
            self.encoder = nn.ModuleList(
                Block(dim, n_heads, mlp_ratio, attn_dropout, resid_dropout, mlp_dropout)
                for _ in range(n_enc_layers)
            )
            self.enc_ln: nn.Module | None = nn.LayerNorm(dim)
            self.cond_mlp: nn.Module | None = None
        else:
            # Chi et al.'s TransformerForDiffusion with n_cond_layers=0: the condition tokens get a
            # per-token MLP (D -> 4D -> Mish -> D) and no attention among them; n_enc_layers unused
            self.encoder = nn.ModuleList()
            self.enc_ln = None
            self.cond_mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.Mish(), nn.Linear(4 * dim, dim))
        # noise embedding: sinusoidal(c_noise) -> Linear -> Mish -> Linear (authors)
        self.sigma_mlp = nn.Sequential(nn.Linear(dim, 2 * dim), nn.Mish(), nn.Linear(2 * dim, dim))
        self.action_in = nn.Linear(action_dim, dim)
        self.action_pos = nn.Parameter(torch.zeros(1, action_chunk, dim)) if action_pos_emb else None
        self.dec_drop = nn.Dropout(embed_dropout)
        self.decoder = nn.ModuleList(
            DecoderBlock(dim, n_heads, mlp_ratio, attn_dropout, resid_dropout, mlp_dropout,
                         causal_cross_attention, adaln_modulation, adaln=noise_conditioning == "adaln")
            for _ in range(n_dec_layers)
        )
        self.dec_ln = nn.LayerNorm(dim)
        self.action_out = nn.Linear(dim, action_dim)
        self._init(adaln_zero_init)

    def _init(self, adaln_zero_init: bool) -> None:
        """N(0, 0.02) Linear weights, zero biases (authors); optionally DiT adaLN-Zero."""
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.normal_(m.weight, std=0.02)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        nn.init.normal_(self.enc_pos, std=0.02)
        if self.action_pos is not None:
            nn.init.normal_(self.action_pos, std=0.02)
        if adaln_zero_init and self.noise_conditioning == "adaln":
            for blk in self.decoder:
                nn.init.zeros_(blk.adaln[-1].weight)
                nn.init.zeros_(blk.adaln[-1].bias)

    def embed_goal_image(self, goal_vec: torch.Tensor) -> torch.Tensor:
        """Goal-image vector (B, goal_dim) -> goal token (B, 1, D)."""
        return self.goal_img_mlp(goal_vec)[:, None]

    def embed_goal_lang(self, lang_vec: torch.Tensor) -> torch.Tensor:
        """Language embedding (B, lang_dim) -> goal token (B, 1, D)."""
        return self.goal_lang_mlp(lang_vec)[:, None]

    @property
    def encoder_needs_noise(self) -> bool:
        """True when the context depends on sigma, so it cannot be cached across denoising steps."""
        return self.noise_conditioning == "token"

    def noise_embedding(self, c_noise: torch.Tensor) -> torch.Tensor:
        """c_noise (B,) -> (B, D): sinusoidal features -> MLP (the paper's latent noise token)."""
        return self.sigma_mlp(sinusoidal_embedding(c_noise, self.dim))

    def encode(
        self, goal_token: torch.Tensor, obs_tokens: torch.Tensor, c_noise: torch.Tensor | None = None
    ) -> torch.Tensor:
        """goal (B, 1, D) + state tokens (B, N-1, D) -> latent goal-conditioned state (B, N, D).

        With noise_conditioning="token", c_noise (B,) is required and its token is appended:
        (B, N + 1, D). With architecture="encoder_free" the tokens skip the encoder.
        """
        toks = [goal_token, obs_tokens]
        if self.noise_conditioning == "token":
            if c_noise is None:
                raise ValueError("noise_conditioning='token' needs c_noise in encode()")
            toks.append(self.noise_embedding(c_noise).to(goal_token.dtype)[:, None])
        x = self.enc_drop(torch.cat(toks, dim=1) + self.enc_pos)
        if self.cond_mlp is not None:
            return self.cond_mlp(x)
        for blk in self.encoder:
            x = blk(x)
        return self.enc_ln(x)

    def decode(self, x_in: torch.Tensor, c_noise: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        """F(c_in x, c_noise): scaled noisy actions (B, T, A), c_noise (B,), context (B, N, D) -> (B, T, A).

        With noise_conditioning="token" the noise is already in `context` and c_noise is unused.
        """
        cond = self.noise_embedding(c_noise) if self.noise_conditioning == "adaln" else None
        h = self._embed_actions(x_in)
        for blk in self.decoder:
            h = blk(h, context, cond)
        return self.action_out(self.dec_ln(h))

    def _embed_actions(self, x_in: torch.Tensor) -> torch.Tensor:
        """Scaled noisy actions (B, T, A) -> decoder input tokens (B, T, D)."""
        h = self.action_in(x_in)
        if self.action_pos is not None:
            h = h + self.action_pos[:, : h.shape[1]]
        return self.dec_drop(h)

    def prepare_decoding(
        self, context: torch.Tensor, c_noise: torch.Tensor
    ) -> tuple[list[tuple[torch.Tensor, ...]], list[tuple[torch.Tensor, ...]]]:
        """The decoder's work that depends on the context or on sigma alone, done once per chunk.

        context (B, N, D) is fixed over a chunk; c_noise (n,) are the schedule's n noise levels,
        the same for every row. Returns each block's cross-attention folded with its context
        (Attention.fold_context) and adaLN modulations (6 x (n, 1, D)): one pass over those
        weights per chunk instead of one per denoising step (`decode_step` uses them).
        """
        if self.encoder_needs_noise:
            raise ValueError("noise_conditioning='token': the context depends on sigma; use decode()")
        folded = [blk.cross_attn.fold_context(context) for blk in self.decoder]
        cond = self.noise_embedding(c_noise)  # (n, D)
        return folded, [blk.modulations(cond) for blk in self.decoder]

    def decode_step(
        self, x_in: torch.Tensor, folded: list[tuple[torch.Tensor, ...]], mods: list[tuple[torch.Tensor, ...]]
    ) -> torch.Tensor:
        """`decode` from `prepare_decoding`'s folded contexts and one level's modulations (6 x (1, 1, D))."""
        h = self._embed_actions(x_in)
        for blk, f, m in zip(self.decoder, folded, mods, strict=True):
            h = blk.forward_prepared(h, f, m)
        return self.action_out(self.dec_ln(h))


__all__ = ["sinusoidal_embedding", "goal_mlp", "Attention", "MLP", "Block", "modulate", "DecoderBlock", "MDTTransformer"]
