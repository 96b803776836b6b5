"""Specification tests for MDT-V: frozen token encoders, the Perceiver, MAP pooling, the policy."""

from __future__ import annotations

import dataclasses
import importlib.util

import pytest
import torch

from models.encoders.perceiver import PerceiverResampler
from models.encoders.vit import ViTTokenEncoder, load_vit_weights
from models.encoders.voltron import load_voltron
from models.mdt.config import CLAConfig, EncoderConfig, MGFConfig, TransformerConfig
from models.mdt.mdtv import (
    PRESETS,
    MAPConfig,
    MDTVConfig,
    MDTVPolicy,
    PerceiverConfig,
    TokenEncoderConfig,
    build_token_encoder,
)
from models.mdt.pooling import MAPPooling
from models.policy import Goal
from models.registry import build_policy
from models.summary import parameter_breakdown
from tests.test_models_mdt import INSTR, make_obs, make_play_batch

pytestmark = pytest.mark.usefixtures("torch_one_thread")


def tiny_config(**overrides: object) -> MDTVConfig:
    """A small MDT-V: 32 px images, an 8 px-patch ViT (16 tokens per image), D 32."""
    cfg = MDTVConfig(
        image_size_static=32, image_size_gripper=24, use_proprio=True,
        aug_shift_static=2, aug_shift_gripper=2,
        encoder=EncoderConfig(goal_encoder="shared", goal_dim=32, lang_dim=32, lang_buckets=512),
        transformer=TransformerConfig(dim=32, n_heads=2, n_enc_layers=1, n_dec_layers=2,
                                      attn_dropout=0.0, resid_dropout=0.0, mlp_dropout=0.0),
        mgf=MGFConfig(image_size=32, patch_size=8, dim=32, n_layers=1, n_heads=2),
        token_encoder=TokenEncoderConfig(image_size=32, patch_size=8, dim=24, depth=1, n_heads=2),
        perceiver=PerceiverConfig(depth=1, n_heads=2, dim_head=8),
        map=MAPConfig(n_heads=4),
    )
    return dataclasses.replace(cfg, **overrides)


# ----- Perceiver --------------------------------------------------------------------------------


def test_perceiver_compresses_any_number_of_tokens_into_its_latents() -> None:
    p = PerceiverResampler(dim=16, depth=2, n_heads=2, dim_head=8, n_latents=3)
    for n in (1, 7, 40):
        assert p(torch.randn(5, n, 16)).shape == (5, 3, 16)
    with pytest.raises(ValueError, match="16"):
        p(torch.randn(5, 7, 12))


def test_perceiver_latents_depend_on_every_token_and_gradients_reach_all_parameters() -> None:
    torch.manual_seed(0)
    p = PerceiverResampler(dim=16, depth=2, n_heads=2, dim_head=8, n_latents=3)
    x = torch.randn(2, 10, 16, requires_grad=True)
    p(x).square().sum().backward()
    assert (x.grad.abs().sum(-1) > 0).all()  # every input token influences the latents
    for name, param in p.named_parameters():
        assert param.grad is not None and param.grad.abs().sum() > 0, name


def test_perceiver_paper_size_matches_the_authors_count() -> None:
    # docs/reference_impl.md, "Parameter counts": the authors' Perceiver (D 384, depth 6, 8 x 64 heads, 3 latents) has 11.81 M
    p = PerceiverResampler(dim=384, depth=6, n_heads=8, dim_head=64, n_latents=3)
    assert abs(sum(q.numel() for q in p.parameters()) / 1e6 - 11.81) < 0.01


# ----- MAP pooling ------------------------------------------------------------------------------


def test_map_pooling_gives_one_vector_per_sample_invariant_to_token_order() -> None:
    torch.manual_seed(0)
    pool = MAPPooling(dim=16, n_heads=4)
    x = torch.randn(3, 5, 16)
    out = pool(x)
    assert out.shape == (3, 16)
    perm = torch.randperm(5)
    torch.testing.assert_close(pool(x[:, perm]), out, rtol=1e-5, atol=1e-5)
    assert not torch.allclose(pool(x + torch.randn_like(x)), out)  # it does look at the tokens


def test_map_pooling_backpropagates_into_tokens_and_its_parameters() -> None:
    torch.manual_seed(0)
    pool = MAPPooling(dim=16, n_heads=4)
    x = torch.randn(3, 5, 16, requires_grad=True)
    pool(x).sum().backward()
    assert x.grad.abs().sum() > 0
    for name, param in pool.named_parameters():
        assert param.grad is not None and param.grad.abs().sum() > 0, name


def test_map_pooling_paper_size_matches_the_authors_count() -> None:
    # docs/reference_impl.md, "Parameter counts": Voltron's MAPBlock at D 384 (the authors' CLA head) has 2.51 M
    pool = MAPPooling(dim=384, n_heads=16)
    assert abs(sum(q.numel() for q in pool.parameters()) / 1e6 - 2.51) < 0.01
    with pytest.raises(ValueError, match="divisible"):
        MAPPooling(dim=30, n_heads=4)


# ----- token encoders ---------------------------------------------------------------------------


def test_vit_s16_gives_196_tokens_of_width_384_and_has_vit_small_size() -> None:
    vit = ViTTokenEncoder()  # ViT-S/16 defaults
    assert vit.n_tokens == 196
    n_params = sum(p.numel() for p in vit.parameters())
    assert abs(n_params / 1e6 - 21.67) < 0.01  # timm vit_small_patch16_224 without its head
    out = vit(torch.randn(1, 3, 224, 224))
    assert out.shape == (1, 196, 384)


def test_vit_random_init_is_reproducible_from_its_seed() -> None:
    a, b, c = (ViTTokenEncoder(32, 8, 16, 1, 2, seed=s) for s in (3, 3, 4))
    x = torch.randn(2, 3, 32, 32)
    torch.testing.assert_close(a(x), b(x))
    assert not torch.allclose(a(x), c(x))


def test_vit_loads_a_local_state_dict_file_and_ignores_a_classifier_head(tmp_path) -> None:
    src = ViTTokenEncoder(32, 8, 16, 1, 2, seed=1)
    state = {**src.state_dict(), "head.weight": torch.zeros(10, 16), "head.bias": torch.zeros(10)}
    path = tmp_path / "vit_s16.pt"
    torch.save({"model": state}, path)
    dst = ViTTokenEncoder(32, 8, 16, 1, 2, seed=2)
    load_vit_weights(dst, path)
    x = torch.randn(2, 3, 32, 32)
    torch.testing.assert_close(dst(x), src(x))


def test_vit_loader_names_the_file_and_the_mismatch(tmp_path) -> None:
    vit = ViTTokenEncoder(32, 8, 16, 1, 2)
    with pytest.raises(FileNotFoundError, match="nope.pt"):
        load_vit_weights(vit, tmp_path / "nope.pt")
    wrong = tmp_path / "wrong.pt"
    torch.save(ViTTokenEncoder(32, 8, 24, 1, 2).state_dict(), wrong)
    with pytest.raises(ValueError, match="wrong.pt.*shape"):
        load_vit_weights(vit, wrong)
    partial = tmp_path / "partial.pt"
    torch.save({k: v for k, v in vit.state_dict().items() if k != "norm.weight"}, partial)
    with pytest.raises(ValueError, match="partial.pt.*norm.weight"):
        load_vit_weights(vit, partial)


@pytest.mark.skipif(importlib.util.find_spec("voltron") is not None, reason="voltron is installed here")
def test_voltron_loader_without_the_package_says_what_to_install_and_where_the_weights_go() -> None:
    with pytest.raises(ImportError, match="pip install voltron-robotics.*v-cond.pt"):
        load_voltron("/nonexistent/cache")
    with pytest.raises(ImportError, match="pip install voltron-robotics"):
        build_token_encoder(TokenEncoderConfig(kind="voltron", weights_path="/nonexistent/cache"))


def test_voltron_loader_with_the_package_but_no_weights_lists_the_missing_files(tmp_path, monkeypatch) -> None:
    # a stand-in `voltron` module: the loader must stop at the file check, before voltron.load
    import sys
    import types

    fake = types.ModuleType("voltron")
    fake.load = lambda *a, **k: pytest.fail("voltron.load must not run (it would download)")
    monkeypatch.setitem(sys.modules, "voltron", fake)
    with pytest.raises(FileNotFoundError, match="v-cond-config.json.*hf-cache"):
        load_voltron(str(tmp_path))
    with pytest.raises(FileNotFoundError, match="weights_path"):
        load_voltron("")


def test_frozen_token_encoder_normalisation_switch_changes_the_input() -> None:
    x = torch.randn(2, 3, 32, 32)
    outs = [
        build_token_encoder(TokenEncoderConfig(image_size=32, patch_size=8, dim=16, depth=1, n_heads=2,
                                               normalization=n))(x)
        for n in ("imagenet", "authors")
    ]
    assert outs[0].shape == outs[1].shape == (2, 16, 16)
    assert not torch.allclose(outs[0], outs[1])


# ----- config -----------------------------------------------------------------------------------


def test_paper_preset_follows_the_mdtv_column_of_the_hyperparameter_table() -> None:
    c = PRESETS["paper"]()
    t, p, te = c.transformer, c.perceiver, c.token_encoder
    assert (t.dim, t.n_enc_layers, t.n_dec_layers, t.n_heads) == (384, 4, 4, 8)
    assert (t.attn_dropout, t.resid_dropout, t.mlp_dropout) == (0.3, 0.1, 0.05)
    assert (p.depth, p.n_heads, p.dim_head, p.n_latents) == (6, 8, 64, 3)
    assert (te.image_size, te.patch_size, te.dim, te.n_tokens) == (224, 16, 384, 196)
    assert c.cla_pooling == "map" and c.n_encoder_tokens == 4  # goal + 3 latents


def test_config_validation_names_the_field_and_value() -> None:
    with pytest.raises(ValueError, match="token_encoder.kind='clip'"):
        TokenEncoderConfig(kind="clip")
    with pytest.raises(ValueError, match="perceiver.n_latents=0"):
        PerceiverConfig(n_latents=0)
    with pytest.raises(ValueError, match="cla_pooling='mean'"):
        tiny_config(cla_pooling="mean")
    with pytest.raises(ValueError, match="cla.token_index=9"):
        tiny_config(cla=CLAConfig(token_index=9))
    cfg = MDTVConfig(perceiver={"n_latents": 5}, token_encoder={"depth": 2})  # dicts, as YAML gives
    assert cfg.perceiver.n_latents == 5 and cfg.n_encoder_tokens == 6


# ----- policy -----------------------------------------------------------------------------------


def test_policy_shapes_for_language_and_image_goals() -> None:
    cfg = tiny_config()
    policy = MDTVPolicy(cfg).eval()
    obs = make_obs(cfg, 3)
    assert policy._obs_tokens(obs).shape == (3, cfg.perceiver.n_latents + 1, cfg.transformer.dim)
    for goal in (Goal(lang=INSTR[:3]), Goal(rgb_static=obs.rgb_static)):
        a = policy.predict_actions(obs, goal)
        assert a.shape == (3, cfg.action_chunk, cfg.action_dim)
        assert a.abs().max() <= 1.0


def _token_cfg(**kw: object) -> TokenEncoderConfig:
    return TokenEncoderConfig(**{"image_size": 32, "patch_size": 8, "dim": 24, "depth": 1, "n_heads": 2, **kw})


# every MDT-V switch, each away from its default once
SWITCHES = {
    "defaults": {},
    "cla_pooling=token": {"cla_pooling": "token"},
    # avg pooling: at 32 px the ResNet ends at 1 x 1, where a spatial softmax has no gradient
    "goal_encoder=resnet": {"encoder": EncoderConfig(goal_encoder="resnet", resnet_base_width=8, pooling="avg",
                                                     goal_dim=32, lang_dim=32, lang_buckets=512)},
    "normalization=authors": {"token_encoder": _token_cfg(normalization="authors")},
    "save_weights=False": {"token_encoder": _token_cfg(save_weights=False)},
}


@pytest.mark.parametrize("switch", list(SWITCHES))
def test_gradients_reach_every_trainable_part_but_not_the_frozen_encoder(switch: str) -> None:
    t = dataclasses.replace(tiny_config().transformer, adaln_zero_init=False)  # else sigma_mlp gets 0
    cfg = tiny_config(transformer=t, **SWITCHES[switch])
    policy = MDTVPolicy(cfg).train()
    assert not policy.token_encoder.net.training  # the frozen network stays in eval mode
    loss, logs = policy.compute_loss(make_play_batch(cfg))
    loss.backward()
    assert {"loss_sm", "loss_mgf", "loss_cla"} <= set(logs)
    frozen = list(policy.token_encoder.parameters())
    assert frozen and all(not p.requires_grad and p.grad is None for p in frozen)
    for name, part in policy.named_children():  # every trainable part learns
        trainable = [p for p in part.parameters() if p.requires_grad]
        if trainable:
            assert sum(float(p.grad.abs().sum()) for p in trainable if p.grad is not None) > 0, name
    for name, p in policy.perceiver.named_parameters():  # and every Perceiver weight
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    assert (policy.cla_pool is None) == (cfg.cla_pooling == "token")
    assert (policy.goal_encoder is None) == (cfg.encoder.goal_encoder == "shared")
    counted = parameter_breakdown(policy)["total"]
    assert counted == sum(p.numel() for p in policy.parameters() if p.requires_grad)


@pytest.mark.parametrize("switch", list(SWITCHES))
def test_save_load_round_trip_gives_identical_actions_for_the_same_noise(switch: str) -> None:
    cfg = tiny_config(**SWITCHES[switch])
    torch.manual_seed(0)
    src = MDTVPolicy(cfg)
    with torch.no_grad():  # move trainable weights off their init so the copy matters
        for p in src.parameters():
            if p.requires_grad:
                p.add_(0.01 * torch.randn_like(p))
    state = src.state_dict()
    assert any(k.startswith("token_encoder.net.") for k in state) == cfg.token_encoder.save_weights
    torch.manual_seed(123)  # another init of every trainable part
    dst = MDTVPolicy(cfg)
    dst.load_state_dict(state)  # strict: frozen weights absent when save_weights=False
    obs = make_obs(cfg, 2)
    noise = torch.randn(2, cfg.action_chunk, cfg.action_dim)
    for goal in (Goal(lang=INSTR[:2]), Goal(rgb_static=obs.rgb_static)):
        a = dst.eval().predict_actions(obs, goal, noise)
        assert a.shape == (2, cfg.action_chunk, cfg.action_dim) and a.abs().max() <= 1.0
        torch.testing.assert_close(a, src.eval().predict_actions(obs, goal, noise), rtol=0, atol=0)
    fresh = MDTVPolicy(cfg).eval()  # not loaded: other trainable weights, other actions
    assert not torch.equal(fresh.predict_actions(obs, Goal(lang=INSTR[:2]), noise),
                           src.predict_actions(obs, Goal(lang=INSTR[:2]), noise))


def test_cla_features_are_map_pooled_or_the_configured_token() -> None:
    for pooling in ("map", "token"):
        cfg = tiny_config(cla_pooling=pooling)
        policy = MDTVPolicy(cfg)
        ctx = torch.randn(4, cfg.n_encoder_tokens, cfg.transformer.dim)
        z = policy._cla_features(ctx)
        assert z.shape == (4, cfg.transformer.dim)
        want = ctx[:, cfg.cla.token_index] if pooling == "token" else policy.cla_pool(ctx)
        torch.testing.assert_close(z, want)


def test_shared_goal_encoder_adds_no_parameters_and_resnet_adds_a_goal_resnet() -> None:
    shared = MDTVPolicy(tiny_config())
    resnet = MDTVPolicy(tiny_config(**SWITCHES["goal_encoder=resnet"]))
    goal_params = sum(p.numel() for p in resnet.goal_encoder.parameters())
    # goal_dim = D here, so the goal-token MLPs have equal sizes: the goal ResNet is the difference
    assert parameter_breakdown(resnet)["total"] - parameter_breakdown(shared)["total"] == goal_params


def test_paper_preset_trainable_size_is_within_3_percent_of_the_papers_40_million() -> None:
    policy = build_policy("mdtv", "paper")
    trainable = parameter_breakdown(policy)["total"]
    assert abs(trainable / 40.0e6 - 1) < 0.03, trainable
    frozen = sum(p.numel() for p in policy.parameters() if not p.requires_grad)
    assert abs(frozen / 1e6 - 21.67) < 0.01  # the ViT-S/16 stand-in for Voltron, not counted


def test_smoke_preset_builds_and_trains_one_step() -> None:
    cfg = PRESETS["smoke"]()
    assert cfg.token_encoder.n_tokens == 64 and cfg.transformer.dim == 128
    policy = build_policy("mdtv", "smoke")
    loss, _ = policy.compute_loss(make_play_batch(cfg, b=2))
    loss.backward()
    assert torch.isfinite(loss)
