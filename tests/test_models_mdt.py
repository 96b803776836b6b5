"""Specification tests for the MDT policy and its parts (tiny configs, CPU, fast)."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from models.encoders.resnet import ResNet18, preprocess_images, random_shift
from models.encoders.text import HashedTextEncoder
from models.mdt.cla import CLAHead, symmetric_info_nce
from models.mdt.config import PRESETS, EncoderConfig, MDTConfig, MGFConfig, TransformerConfig
from models.mdt.mgf import MGFHead, masked_patch_loss, patchify
from models.mdt.policy import MDTPolicy
from models.mdt.transformer import MDTTransformer
from models.policy import Goal, Observation, PlayBatch, TrainBatch
from models.registry import REGISTRY, PolicySpec, build_policy

INSTR = ["open the drawer", "push the red block left", "turn on the lamp", "lift the pink block"]


pytestmark = pytest.mark.usefixtures("torch_one_thread")


def tiny_config(**overrides: object) -> MDTConfig:
    """A few-thousand-parameter MDT at 32 px."""
    cfg = MDTConfig(
        image_size_static=32, image_size_gripper=24, use_proprio=True,
        aug_shift_static=2, aug_shift_gripper=2,
        encoder=EncoderConfig(resnet_base_width=8, goal_dim=32, lang_dim=32, lang_buckets=512),
        transformer=TransformerConfig(dim=32, n_heads=2, n_enc_layers=1, n_dec_layers=2,
                                      attn_dropout=0.0, resid_dropout=0.0, mlp_dropout=0.0),
        mgf=MGFConfig(image_size=32, patch_size=8, dim=32, n_layers=1, n_heads=2),
    )
    return dataclasses.replace(cfg, **overrides)


def make_obs(cfg: MDTConfig, b: int, seed: int = 0) -> Observation:
    g = torch.Generator().manual_seed(seed)
    s, gr = cfg.image_size_static, cfg.image_size_gripper
    return Observation(
        rgb_static=torch.randint(0, 256, (b, s, s, 3), dtype=torch.uint8, generator=g),
        rgb_gripper=torch.randint(0, 256, (b, gr, gr, 3), dtype=torch.uint8, generator=g),
        robot_obs=torch.randn(b, 15, generator=g),
    )


def make_train_batch(cfg: MDTConfig, b: int, lang: bool, seed: int = 0) -> TrainBatch:
    g = torch.Generator().manual_seed(seed + 100)
    obs = make_obs(cfg, b, seed)
    s = cfg.image_size_static
    return TrainBatch(
        obs=obs,
        actions=torch.rand(b, cfg.action_chunk, cfg.action_dim, generator=g) * 2 - 1,
        goal_rgb_static=torch.randint(0, 256, (b, s, s, 3), dtype=torch.uint8, generator=g),
        future_rgb_static=torch.randint(0, 256, (b, s, s, 3), dtype=torch.uint8, generator=g),
        future_rgb_gripper=obs.rgb_gripper.clone(),
        lang=[INSTR[i % len(INSTR)] for i in range(b)] if lang else None,
    )


def make_play_batch(cfg: MDTConfig, b: int = 4, with_lang: bool = True) -> PlayBatch:
    return PlayBatch(
        vis=make_train_batch(cfg, b, lang=False, seed=0),
        lang=make_train_batch(cfg, b, lang=True, seed=1) if with_lang else None,
    )


# ----- config and registry ------------------------------------------------------------------


def test_paper_preset_follows_the_paper_hyperparameter_tables() -> None:
    c = PRESETS["paper"]()
    t = c.transformer
    assert (t.n_enc_layers, t.n_dec_layers, t.n_heads, t.dim) == (4, 6, 8, 512)
    assert (t.attn_dropout, t.resid_dropout, t.mlp_dropout) == (0.3, 0.1, 0.05)
    assert (c.action_chunk, c.action_dim, c.image_size_static, c.image_size_gripper) == (10, 7, 224, 84)
    m = c.mgf
    assert (m.n_layers, m.dim, m.image_size, m.patch_size, m.mask_ratio, m.foresight) == (6, 192, 112, 16, 0.75, 3)
    assert m.norm_pixel_loss and m.weight == 0.1 and c.cla.weight == 0.1 and c.cla.token_index == 1
    d = c.diffusion
    assert (d.sigma_data, d.sigma_min, d.sigma_max, d.sampling_steps) == (0.5, 0.001, 80.0, 10)
    assert not c.use_proprio and (c.aug_shift_static, c.aug_shift_gripper) == (10, 4)


def test_presets_return_fresh_configs() -> None:
    a, b = PRESETS["smoke"](), PRESETS["smoke"]()
    a.mgf.weight = 5.0
    assert b.mgf.weight == 0.1


def test_config_validation_names_the_field_and_value() -> None:
    with pytest.raises(ValueError, match=r"transformer\.dim=100"):
        MDTConfig(transformer=TransformerConfig(dim=100, n_heads=8))
    with pytest.raises(ValueError, match=r"mgf\.mask_ratio=0\.0"):
        MGFConfig(mask_ratio=0.0)
    with pytest.raises(ValueError, match=r"encoder\.pooling='max'"):
        EncoderConfig(pooling="max")


def test_config_accepts_nested_sections_as_dicts() -> None:
    c = MDTConfig(mgf={"dim": 64, "n_heads": 4}, transformer={"dim": 64, "n_heads": 4})
    assert isinstance(c.mgf, MGFConfig) and c.mgf.dim == 64 and c.transformer.dim == 64
    with pytest.raises(ValueError, match="unknown keys"):
        MDTConfig(mgf={"bogus": 1})


def test_registry_builds_mdt_and_rejects_unknown_names_listing_valid_ones() -> None:
    assert isinstance(REGISTRY["mdt"], PolicySpec) and set(REGISTRY["mdt"].presets) >= {"paper", "smoke"}
    assert isinstance(build_policy("mdt", tiny_config()), MDTPolicy)
    with pytest.raises(KeyError, match="mdt"):
        build_policy("nope", tiny_config())


# ----- encoders -----------------------------------------------------------------------------


@pytest.mark.parametrize("pooling", ["spatial_softmax", "avg"])
def test_resnet_gives_one_token_per_image_from_uint8_or_float(pooling: str) -> None:
    net = ResNet18(out_dim=24, base_width=8, pooling=pooling)
    u8 = torch.randint(0, 256, (3, 40, 40, 3), dtype=torch.uint8)
    assert net(u8).shape == (3, 24)
    assert torch.allclose(net(u8), net(preprocess_images(u8)), atol=1e-5)
    norms = [m for m in net.modules() if isinstance(m, torch.nn.GroupNorm)]
    assert norms and all(n.num_groups == max(1, n.num_channels // 16) for n in norms)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in net.modules())


def test_standard_width_resnet18_has_resnet18_parameter_count() -> None:
    # torchvision resnet18 without fc: 11,176,512; + Linear(512, 512) for the avg-pooled token
    net = ResNet18(out_dim=512, base_width=64, pooling="avg")
    assert sum(p.numel() for p in net.parameters()) == 11_176_512 + 512 * 512 + 512


def test_preprocess_resizes_only_when_size_differs() -> None:
    u8 = torch.randint(0, 256, (2, 30, 30, 3), dtype=torch.uint8)
    assert preprocess_images(u8, 30).shape == (2, 3, 30, 30)
    assert preprocess_images(u8, 16).shape == (2, 3, 16, 16)


def test_random_shift_keeps_shape_and_moves_content_by_at_most_pad() -> None:
    x = torch.arange(2 * 1 * 8 * 8, dtype=torch.float32).view(2, 1, 8, 8)
    y = random_shift(x, 2)
    assert y.shape == x.shape
    for i in range(2):
        # each output is some integer translate of the replicate-padded input
        padded = torch.nn.functional.pad(x[i : i + 1], (2, 2, 2, 2), mode="replicate")[0, 0]
        assert any(torch.equal(y[i, 0], padded[dy : dy + 8, dx : dx + 8]) for dy in range(5) for dx in range(5))


def test_text_encoder_is_frozen_deterministic_unit_norm_and_caches_sentences() -> None:
    a, b = HashedTextEncoder(dim=64), HashedTextEncoder(dim=64)
    assert sum(p.numel() for p in a.parameters()) == 0
    ea, eb = a(INSTR), b(INSTR)
    assert torch.equal(ea, eb) and ea.shape == (4, 64)
    assert torch.allclose(ea.norm(dim=1), torch.ones(4))
    assert torch.allclose(a(["Open the drawer!"]), a(["open the drawer"]))  # case/punctuation-blind
    assert (ea @ ea.t()).fill_diagonal_(0).max() < 0.9
    assert set(a._cache) >= set(INSTR)


# ----- transformer --------------------------------------------------------------------------


def test_decoder_action_token_i_does_not_depend_on_later_tokens() -> None:
    torch.manual_seed(0)
    net = MDTTransformer(dim=32, n_heads=2, n_enc_layers=1, n_dec_layers=2, goal_dim=8, lang_dim=8,
                         attn_dropout=0.0, resid_dropout=0.0, mlp_dropout=0.0, adaln_zero_init=False).eval()
    x = torch.randn(2, 10, 7)
    ctx = torch.randn(2, 3, 32)
    c_noise = torch.tensor([0.1, -0.5])
    base = net.decode(x, c_noise, ctx)
    for i in (0, 4, 8):
        x2 = x.clone()
        x2[:, i + 1 :] += torch.randn_like(x2[:, i + 1 :])
        out = net.decode(x2, c_noise, ctx)
        assert torch.allclose(out[:, : i + 1], base[:, : i + 1], atol=1e-6)
        assert not torch.allclose(out[:, i + 1 :], base[:, i + 1 :], atol=1e-4)


def test_authors_causal_cross_attention_hides_later_context_tokens_from_first_action_token() -> None:
    torch.manual_seed(0)
    kw = dict(dim=32, n_heads=2, n_enc_layers=1, n_dec_layers=1, goal_dim=8, lang_dim=8,
              attn_dropout=0.0, resid_dropout=0.0, mlp_dropout=0.0)
    x, c_noise = torch.randn(1, 10, 7), torch.zeros(1)
    ctx = torch.randn(1, 3, 32)
    ctx2 = ctx.clone()
    ctx2[:, 1:] += 1.0
    quirk = MDTTransformer(causal_cross_attention=True, **kw).eval()
    assert torch.allclose(quirk.decode(x, c_noise, ctx)[:, 0], quirk.decode(x, c_noise, ctx2)[:, 0], atol=1e-6)
    clean = MDTTransformer(causal_cross_attention=False, **kw).eval()
    assert not torch.allclose(clean.decode(x, c_noise, ctx)[:, 0], clean.decode(x, c_noise, ctx2)[:, 0], atol=1e-6)


def test_adaln_zero_init_makes_decoder_blocks_start_as_self_attention_and_mlp_free() -> None:
    net = MDTTransformer(dim=32, n_heads=2, n_dec_layers=2, goal_dim=8, lang_dim=8, adaln_zero_init=True)
    for blk in net.decoder:
        assert blk.adaln[-1].weight.abs().sum() == 0 and blk.adaln[-1].bias.abs().sum() == 0


# ----- MGF ----------------------------------------------------------------------------------


def test_mgf_loss_counts_only_masked_patches() -> None:
    torch.manual_seed(0)
    pred, target = torch.randn(3, 16, 48), torch.randn(3, 16, 48)
    mask = torch.rand(3, 16) < 0.75
    mask[:, 0], mask[:, 1] = True, False
    for norm in (False, True):
        base = masked_patch_loss(pred, target, mask, norm)
        p2, t2 = pred.clone(), target.clone()
        p2[~mask] += 10.0
        t2[~mask] = torch.randn_like(t2[~mask]) * 5
        assert masked_patch_loss(p2, t2, mask, norm).item() == pytest.approx(base.item(), rel=1e-6)
        p3 = pred.clone()
        p3[mask] += 1.0
        assert masked_patch_loss(p3, target, mask, norm).item() != pytest.approx(base.item(), rel=1e-3)


def test_mgf_head_loss_is_mse_of_masked_patches_against_normalised_targets() -> None:
    torch.manual_seed(0)
    head = MGFHead(latent_dim=16, image_size=32, patch_size=8, dim=32, n_layers=1, n_heads=2,
                   mask_ratio=0.5, norm_pixel_loss=True)
    latent, img = torch.randn(2, 3, 16), torch.randn(2, 3, 32, 32)
    torch.manual_seed(1)
    loss, mask = head(latent, img)
    assert mask.shape == (2, 16) and mask.dtype == torch.bool and (mask.sum(1) == 8).all()
    torch.manual_seed(1)
    pred, target, mask2 = head.reconstruct(latent, img)
    assert torch.equal(mask, mask2) and torch.equal(target, patchify(img, 8))
    t = (target - target.mean(-1, keepdim=True)) / (target.var(-1, keepdim=True) + 1e-6).sqrt()
    assert loss.item() == pytest.approx(((pred - t) ** 2).mean(-1)[mask].mean().item(), rel=1e-5)


def test_mgf_mask_ratio_one_masks_every_patch() -> None:
    head = MGFHead(latent_dim=16, image_size=32, patch_size=8, dim=32, n_layers=1, n_heads=2, mask_ratio=1.0)
    _, mask = head(torch.randn(2, 3, 16), torch.randn(2, 3, 32, 32))
    assert mask.all()


def test_mgf_reconstruction_depends_on_the_encoder_latent() -> None:
    head = MGFHead(latent_dim=16, image_size=32, patch_size=8, dim=32, n_layers=1, n_heads=2, mask_ratio=1.0)
    img = torch.randn(1, 3, 32, 32)
    mask = torch.ones(1, 16, dtype=torch.bool)
    p1, _, _ = head.reconstruct(torch.randn(1, 3, 16), img, mask)
    p2, _, _ = head.reconstruct(torch.randn(1, 3, 16), img, mask)
    assert not torch.allclose(p1, p2)


# ----- CLA ----------------------------------------------------------------------------------


def test_cla_is_about_log_batch_size_for_unrelated_embeddings_and_low_for_aligned_ones() -> None:
    torch.manual_seed(0)
    b = 64
    head = CLAHead(0.07)
    assert head.logit_scale.item() == pytest.approx(math.log(1 / 0.07))
    z_img, z_lang = torch.randn(b, 512), torch.randn(b, 512)
    unrelated = head(z_img, z_lang).item()
    assert unrelated == pytest.approx(math.log(b), abs=0.4)
    aligned = head(z_img, z_img + 0.05 * torch.randn(b, 512)).item()
    assert aligned < 0.05 * math.log(b)


def test_cla_is_symmetric_in_the_two_modalities() -> None:
    a, b = torch.randn(8, 16), torch.randn(8, 16)
    s = torch.tensor(2.0)
    assert symmetric_info_nce(a, b, s).item() == pytest.approx(symmetric_info_nce(b, a, s).item(), rel=1e-6)


# ----- policy -------------------------------------------------------------------------------


def test_predict_actions_returns_clipped_chunks_for_language_and_image_goals() -> None:
    cfg = tiny_config()
    pol = MDTPolicy(cfg).eval()
    obs = make_obs(cfg, 3)
    for goal in (Goal(lang=INSTR[:3]), Goal(rgb_static=make_obs(cfg, 3, seed=5).rgb_static)):
        a = pol.predict_actions(obs, goal)
        assert a.shape == (3, cfg.action_chunk, cfg.action_dim)
        assert a.abs().max() <= 1.0 and torch.isfinite(a).all()


def test_predict_actions_resizes_images_of_another_size() -> None:
    cfg = tiny_config()
    pol = MDTPolicy(cfg).eval()
    obs = Observation(torch.randint(0, 256, (2, 40, 40, 3), dtype=torch.uint8),
                      torch.randint(0, 256, (2, 30, 30, 3), dtype=torch.uint8), torch.zeros(2, 15))
    assert pol.predict_actions(obs, Goal(lang=INSTR[:2])).shape == (2, 10, 7)


def test_predict_actions_is_deterministic_given_noise_and_cache_does_not_change_actions() -> None:
    cfg = tiny_config()
    torch.manual_seed(0)
    pol = MDTPolicy(cfg).eval()
    obs, goal = make_obs(cfg, 2), Goal(lang=INSTR[:2])
    noise = torch.randn(2, 10, 7)
    a1 = pol.predict_actions(obs, goal, noise)
    a2 = pol.predict_actions(obs, goal, noise)
    assert torch.equal(a1, a2)
    assert not torch.allclose(a1, pol.predict_actions(obs, goal, torch.randn(2, 10, 7)))
    pol.cfg = dataclasses.replace(cfg, cache_encoder=False)
    assert torch.allclose(pol.predict_actions(obs, goal, noise), a1, atol=1e-6)


def test_state_dict_round_trip_gives_identical_actions() -> None:
    cfg = tiny_config()
    torch.manual_seed(0)
    a = MDTPolicy(cfg)
    a.set_normalization({"robot_obs": {"mean": [0.5] * 15, "std": [2.0] * 15}})
    a.eval()
    torch.manual_seed(1)
    b = MDTPolicy(cfg)
    b.load_state_dict(a.state_dict())
    b.eval()
    assert torch.equal(b.robot_obs_std, torch.full((15,), 2.0))
    obs, goal, noise = make_obs(cfg, 2), Goal(lang=INSTR[:2]), torch.randn(2, 10, 7)
    assert torch.equal(a.predict_actions(obs, goal, noise), b.predict_actions(obs, goal, noise))


def test_set_normalization_rejects_wrong_length_statistics() -> None:
    pol = MDTPolicy(tiny_config())
    with pytest.raises(ValueError, match="proprio_dim"):
        pol.set_normalization({"robot_obs": {"mean": [0.0] * 3, "std": [1.0] * 3}})


def test_compute_loss_reports_each_part_and_combines_them_with_the_configured_weights() -> None:
    cfg = tiny_config()
    torch.manual_seed(0)
    pol = MDTPolicy(cfg)
    loss, logs = pol.compute_loss(make_play_batch(cfg))
    assert set(logs) == {"loss_sm", "loss_mgf", "loss_cla", "loss"}
    assert all(isinstance(v, float) for v in logs.values())
    # equal batch sizes: (sm_v + a mgf_v + sm_l + a mgf_l + b cla) / 2
    expect = logs["loss_sm"] + cfg.mgf.weight * logs["loss_mgf"] + cfg.cla.weight * logs["loss_cla"] / 2
    assert loss.item() == pytest.approx(expect, rel=1e-5) and logs["loss"] == pytest.approx(loss.item())
    _, vis_only = pol.compute_loss(make_play_batch(cfg, with_lang=False))
    assert "loss_cla" not in vis_only
    assert vis_only["loss"] == pytest.approx(vis_only["loss_sm"] + cfg.mgf.weight * vis_only["loss_mgf"], rel=1e-5)


def test_fused_and_per_part_training_passes_give_the_same_loss() -> None:
    cfg = tiny_config()
    torch.manual_seed(0)
    pol = MDTPolicy(cfg).eval()  # eval: no augmentation, so both paths see the same pixels
    batch = make_play_batch(cfg)
    torch.manual_seed(7)
    fused, logs_f = pol.compute_loss(batch)
    pol.cfg = dataclasses.replace(cfg, fuse_batches=False)
    torch.manual_seed(7)
    split, logs_s = pol.compute_loss(batch)
    assert split.item() == pytest.approx(fused.item(), rel=1e-5)
    assert logs_s == pytest.approx(logs_f, rel=1e-5)


def test_disabled_auxiliary_losses_are_absent() -> None:
    cfg = tiny_config()
    cfg = dataclasses.replace(cfg, mgf=dataclasses.replace(cfg.mgf, enabled=False),
                              cla=dataclasses.replace(cfg.cla, enabled=False))
    pol = MDTPolicy(cfg)
    assert pol.mgf is None and pol.cla is None
    loss, logs = pol.compute_loss(make_play_batch(cfg))
    assert set(logs) == {"loss_sm", "loss"} and loss.item() == pytest.approx(logs["loss_sm"], rel=1e-6)


def test_compute_loss_backpropagates_into_every_trainable_part() -> None:
    cfg = tiny_config()
    pol = MDTPolicy(cfg)
    loss, _ = pol.compute_loss(make_play_batch(cfg))
    loss.backward()
    for name in ("static_encoder", "gripper_encoder", "goal_encoder", "proprio_encoder", "transformer", "mgf", "cla"):
        grads = [p.grad for p in getattr(pol, name).parameters()]
        assert any(g is not None and g.abs().sum() > 0 for g in grads), name


def test_loss_decreases_when_overfitting_one_tiny_batch() -> None:
    cfg = tiny_config()
    torch.manual_seed(0)
    pol = MDTPolicy(cfg)
    batch = make_play_batch(cfg, b=4)
    # one demonstrated chunk for every window: memorisable in a few dozen steps
    chunk = torch.linspace(-0.8, 0.8, cfg.action_chunk * cfg.action_dim).view(1, cfg.action_chunk, -1)
    batch.vis.actions = chunk.repeat(4, 1, 1)
    batch.lang.actions = chunk.repeat(4, 1, 1)

    def eval_loss() -> float:
        # fixed sigma/noise/mask draws so before and after are comparable
        state = torch.get_rng_state()
        torch.manual_seed(123)
        vals = [pol.compute_loss(batch)[1]["loss_sm"] for _ in range(4)]
        torch.set_rng_state(state)
        return sum(vals) / len(vals)

    pol.eval()
    before = eval_loss()
    pol.train()
    opt = torch.optim.AdamW(pol.parameters(), lr=3e-3, betas=(0.9, 0.9), weight_decay=0.0)
    for _ in range(30):
        loss, _ = pol.compute_loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    pol.eval()
    after = eval_loss()
    assert after < 0.6 * before, (before, after)


def test_smoke_preset_builds_and_trains_one_step() -> None:
    pol = build_policy("mdt", "smoke")
    cfg = pol.cfg
    loss, logs = pol.compute_loss(make_play_batch(cfg, b=2))
    loss.backward()
    assert math.isfinite(logs["loss"])
