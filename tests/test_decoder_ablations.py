"""Specification tests for the paper's transformer ablations (Sec. Transformer Architecture):
noise level as an encoder token instead of adaLN, and Chi et al.'s encoder-free transformer."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from models.config import config_to_dict
from models.mdt.config import MDTConfig, TransformerConfig
from models.mdt.policy import MDTPolicy
from models.mdt.transformer import MDTTransformer
from models.policy import Goal
from tests.test_models_mdt import INSTR, make_obs, make_play_batch, tiny_config

pytestmark = pytest.mark.usefixtures("torch_one_thread")

VARIANTS = [
    ("adaln", "encoder_decoder"),  # MDT
    ("token", "encoder_decoder"),  # paper Abl. 1
    ("token", "encoder_free"),  # paper Abl. 2 (Chi et al.)
    ("adaln", "encoder_free"),
]


def variant_config(noise_conditioning: str, architecture: str, **overrides: object) -> MDTConfig:
    """tiny_config with one transformer variant."""
    cfg = tiny_config(**overrides)
    t = dataclasses.replace(cfg.transformer, noise_conditioning=noise_conditioning, architecture=architecture)
    return dataclasses.replace(cfg, transformer=t)


def tiny_net(**kw: object) -> MDTTransformer:
    """A bare tiny score network (goal + 2 state tokens)."""
    return MDTTransformer(dim=32, n_heads=2, n_enc_layers=1, n_dec_layers=2, goal_dim=8, lang_dim=8,
                          attn_dropout=0.0, resid_dropout=0.0, mlp_dropout=0.0, **kw).eval()


def _inputs(b: int = 3) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(0)
    return (torch.randn(b, 1, 32, generator=g), torch.randn(b, 2, 32, generator=g),
            torch.randn(b, 10, 7, generator=g), torch.randn(b, generator=g))


@pytest.mark.parametrize(("noise", "arch"), VARIANTS)
def test_variant_shapes(noise: str, arch: str) -> None:
    net = tiny_net(noise_conditioning=noise, architecture=arch)
    goal, obs, x, c_noise = _inputs()
    ctx = net.encode(goal, obs, c_noise)
    assert ctx.shape == (3, 3 + int(noise == "token"), 32)
    assert net.decode(x, c_noise, ctx).shape == (3, 10, 7)
    assert net.encoder_needs_noise == (noise == "token")


def test_noise_token_variant_has_no_adaln_and_conditions_through_the_encoder() -> None:
    net = tiny_net(noise_conditioning="token")
    assert all(blk.adaln is None for blk in net.decoder)
    goal, obs, x, c_noise = _inputs()
    with pytest.raises(ValueError, match="needs c_noise"):
        net.encode(goal, obs)
    ctx = net.encode(goal, obs, c_noise)
    # the decoder ignores its c_noise argument: sigma reaches it only through the context
    assert torch.equal(net.decode(x, c_noise, ctx), net.decode(x, c_noise + 1.0, ctx))
    ctx2 = net.encode(goal, obs, c_noise + 1.0)
    assert not torch.allclose(ctx, ctx2)
    assert not torch.allclose(net.decode(x, c_noise, ctx), net.decode(x, c_noise, ctx2))
    adaln = tiny_net()
    n = sum(p.numel() for p in net.parameters())
    # 2 decoder blocks x Linear(D, 6D) less, one more encoder position
    assert sum(p.numel() for p in adaln.parameters()) - n == 2 * (32 * 6 * 32 + 6 * 32) - 32


def test_encoder_free_tokens_do_not_mix_before_the_decoder() -> None:
    net = tiny_net(architecture="encoder_free")
    assert len(net.encoder) == 0 and net.cond_mlp is not None
    goal, obs, x, c_noise = _inputs()
    ctx = net.encode(goal, obs, c_noise)
    ctx_other_goal = net.encode(goal + 1.0, obs, c_noise)
    assert torch.equal(ctx[:, 1:], ctx_other_goal[:, 1:])  # state tokens untouched by the goal
    assert not torch.allclose(ctx[:, 0], ctx_other_goal[:, 0])
    # MDT's encoder mixes them
    mdt = tiny_net()
    assert not torch.equal(mdt.encode(goal, obs)[:, 1:], mdt.encode(goal + 1.0, obs)[:, 1:])


@pytest.mark.parametrize(("noise", "arch"), VARIANTS)
def test_variant_trains_gradients_reach_every_trainable_part(noise: str, arch: str) -> None:
    torch.manual_seed(0)
    pol = MDTPolicy(variant_config(noise, arch)).train()
    loss, logs = pol.compute_loss(make_play_batch(pol.cfg, b=3))
    assert torch.isfinite(loss) and {"loss_sm", "loss_mgf", "loss_cla"} <= set(logs)
    loss.backward()
    no_grad = [n for n, p in pol.named_parameters() if p.requires_grad and p.grad is None]
    assert no_grad == []
    t = pol.transformer
    if noise == "token":  # the noise MLP learns through the noise token
        assert all(p.grad.abs().sum() > 0 for p in t.sigma_mlp.parameters())
    else:  # adaLN-Zero: at init only the zeroed modulation layers get a gradient
        assert all(blk.adaln[-1].weight.grad.abs().sum() > 0 for blk in t.decoder)
    if arch == "encoder_free":
        assert all(p.grad.abs().sum() > 0 for p in t.cond_mlp.parameters())
    else:
        assert all(p.grad.abs().sum() > 0 for p in t.encoder.parameters())


@pytest.mark.parametrize(("noise", "arch"), VARIANTS[1:])
def test_variant_fused_and_separate_batches_give_the_same_loss(noise: str, arch: str) -> None:
    batch = make_play_batch(variant_config(noise, arch), b=3)
    losses = []
    for fuse in (True, False):
        torch.manual_seed(0)
        pol = MDTPolicy(variant_config(noise, arch, fuse_batches=fuse, aug_shift_static=0,
                                       aug_shift_gripper=0)).train()
        torch.manual_seed(5)
        losses.append(pol.compute_loss(batch)[1])
    for key in ("loss_sm", "loss_mgf", "loss_cla"):
        assert losses[0][key] == pytest.approx(losses[1][key], rel=1e-4), key


@pytest.mark.parametrize(("noise", "arch"), VARIANTS)
def test_variant_save_load_round_trip_gives_identical_actions(noise: str, arch: str, tmp_path) -> None:
    torch.manual_seed(0)
    a = MDTPolicy(variant_config(noise, arch)).eval()
    torch.save({"config": config_to_dict(a.cfg), "weights": a.state_dict()}, tmp_path / "policy.pt")
    saved = torch.load(tmp_path / "policy.pt", weights_only=True)
    torch.manual_seed(1)
    b = MDTPolicy(MDTConfig(**saved["config"]))
    b.load_state_dict(saved["weights"])
    b.eval()
    obs, noise_start = make_obs(a.cfg, 2), torch.randn(2, 10, 7)
    for goal in (Goal(lang=INSTR[:2]), Goal(rgb_static=make_obs(a.cfg, 2, seed=3).rgb_static)):
        act = a.predict_actions(obs, goal, noise_start)
        assert act.shape == (2, 10, 7) and act.abs().max() <= 1.0
        assert torch.equal(act, b.predict_actions(obs, goal, noise_start))
        assert not torch.allclose(act, a.predict_actions(obs, goal, torch.randn(2, 10, 7)))


def test_noise_token_sampling_reencodes_every_step() -> None:
    """The context depends on sigma, so the chunk cache must not be used (same actions either way)."""
    torch.manual_seed(0)
    pol = MDTPolicy(variant_config("token", "encoder_decoder")).eval()
    calls = []
    hook = pol.transformer.enc_ln.register_forward_hook(lambda *_: calls.append(1))
    obs, goal, noise = make_obs(pol.cfg, 2), Goal(lang=INSTR[:2]), torch.randn(2, 10, 7)
    cached = pol.predict_actions(obs, goal, noise)
    assert len(calls) == pol.cfg.diffusion.sampling_steps
    pol.cfg = dataclasses.replace(pol.cfg, cache_encoder=False)
    assert torch.equal(pol.predict_actions(obs, goal, noise), cached)
    hook.remove()


def test_bad_ablation_values_name_the_key() -> None:
    with pytest.raises(ValueError, match="transformer.noise_conditioning='film'"):
        TransformerConfig(noise_conditioning="film")
    with pytest.raises(ValueError, match="transformer.architecture='decoder_only'"):
        TransformerConfig(architecture="decoder_only")
