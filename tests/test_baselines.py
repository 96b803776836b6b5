"""Specification tests for the baselines MT-ACT (+ MGF) and Distill-D, and the baselines sweep."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from models.distill_d.config import PRESETS as DD_PRESETS
from models.distill_d.config import DistillDConfig, UNetConfig
from models.distill_d.policy import DistillDPolicy
from models.distill_d.unet import ConditionalUnet1D
from models.mdt.config import EncoderConfig, MGFConfig
from models.mt_act.config import PRESETS as ACT_PRESETS
from models.mt_act.config import ACTTransformerConfig, CVAEConfig, MTACTConfig
from models.mt_act.network import feature_map_side, kl_divergence
from models.mt_act.policy import MTACTPolicy
from models.policy import Goal, Observation, PlayBatch, TrainBatch
from models.registry import REGISTRY, build_policy
from models.summary import parameter_breakdown

INSTR = ["open the drawer", "push the red block left", "turn on the lamp", "lift the pink block"]

pytestmark = pytest.mark.usefixtures("torch_one_thread")

_ENC = EncoderConfig(resnet_base_width=8, goal_dim=32, lang_dim=32, lang_buckets=512)


def tiny_act(**overrides: object) -> MTACTConfig:
    """A few-thousand-parameter MT-ACT at 32 px (feature maps 1x1)."""
    cfg = MTACTConfig(
        image_size_static=64, image_size_gripper=32, use_proprio=True, aug_shift_static=2,
        aug_shift_gripper=2, encoder=_ENC,
        transformer=ACTTransformerConfig(dim=32, n_heads=2, n_enc_layers=1, n_dec_layers=2, ff_dim=64,
                                         attn_dropout=0.0, resid_dropout=0.0, mlp_dropout=0.0),
        cvae=CVAEConfig(dim=32, n_layers=1, n_heads=2),
        mgf=MGFConfig(enabled=False, image_size=32, patch_size=8, dim=32, n_layers=1, n_heads=2),
    )
    return dataclasses.replace(cfg, **overrides)


def tiny_dd(**overrides: object) -> DistillDConfig:
    """A small Distill-D at 32 px, channels [16, 32]."""
    cfg = DistillDConfig(
        image_size_static=32, image_size_gripper=32, use_proprio=True, aug_shift_static=2,
        aug_shift_gripper=2, obs_feature_dim=32, encoder=_ENC,
        unet=UNetConfig(down_dims=(16, 32), step_embed_dim=16),
    )
    return dataclasses.replace(cfg, **overrides)


def make_train_batch(cfg, b: int, lang: bool, seed: int = 0) -> TrainBatch:
    """Random uint8 images, actions in [-1, 1], instructions for labelled windows."""
    g = torch.Generator().manual_seed(seed)
    s, gr = cfg.image_size_static, cfg.image_size_gripper
    obs = Observation(
        rgb_static=torch.randint(0, 256, (b, s, s, 3), dtype=torch.uint8, generator=g),
        rgb_gripper=torch.randint(0, 256, (b, gr, gr, 3), dtype=torch.uint8, generator=g),
        robot_obs=torch.randn(b, 15, generator=g),
    )
    return TrainBatch(
        obs=obs,
        actions=torch.rand(b, cfg.action_chunk, cfg.action_dim, generator=g) * 2 - 1,
        goal_rgb_static=torch.randint(0, 256, (b, s, s, 3), dtype=torch.uint8, generator=g),
        future_rgb_static=torch.randint(0, 256, (b, s, s, 3), dtype=torch.uint8, generator=g),
        future_rgb_gripper=obs.rgb_gripper.clone(),
        lang=[INSTR[i % len(INSTR)] for i in range(b)] if lang else None,
    )


def make_play_batch(cfg, b: int = 4, with_lang: bool = True) -> PlayBatch:
    return PlayBatch(vis=make_train_batch(cfg, b, False, 0),
                     lang=make_train_batch(cfg, b, True, 1) if with_lang else None)


BUILDERS = {"mt_act": (MTACTPolicy, tiny_act), "distill_d": (DistillDPolicy, tiny_dd)}


def build_tiny(name: str, seed: int = 0, **overrides: object):
    cls, make = BUILDERS[name]
    torch.manual_seed(seed)
    return cls(make(**overrides))


# ----- presets, registry, sizes -------------------------------------------------------------


def test_paper_presets_follow_the_paper_tables() -> None:
    a = ACT_PRESETS["paper"]()
    t = a.transformer
    assert (t.n_enc_layers, t.n_dec_layers, t.n_heads, t.dim, a.action_chunk) == (4, 6, 8, 512, 10)
    assert (t.attn_dropout, t.resid_dropout, t.mlp_dropout) == (0.1, 0.1, 0.1)
    assert (a.cvae.latent_dim, a.cvae.kl_weight, a.cvae.n_layers, a.cvae.dim) == (32, 50.0, 2, 192)
    assert not a.mgf.enabled and not a.use_proprio
    d = DD_PRESETS["paper"]()
    assert d.unet.down_dims == (512, 1024, 2048) and d.unet.step_embed_dim == 256 and d.action_chunk == 8
    dd = d.diffusion
    assert (dd.sigma_max, dd.sigma_min, dd.sigma_data, dd.sampling_steps) == (80.0, 0.001, 0.5, 10)


@pytest.mark.parametrize("name", ["mt_act", "distill_d"])
def test_registry_builds_both_presets(name: str) -> None:
    spec = REGISTRY[name]
    assert set(spec.presets) >= {"paper", "smoke"}
    policy = build_policy(name, "smoke")
    assert isinstance(policy, spec.policy_cls) and policy.cfg.image_size_static == 96
    assert isinstance(build_policy(name, {"action_chunk": 8}), spec.policy_cls)


@pytest.mark.slow
def test_paper_presets_have_the_papers_trainable_parameter_counts() -> None:
    # paper: Distill-D 296.6 M in the 1-D CNN + 22.4 M in two ResNet-18s = 318 M (frozen CLIP
    # goal encoders not counted); here the goal ResNet and lang_proj stand in for CLIP
    counts = parameter_breakdown(build_policy("distill_d", "paper"))
    assert counts["U-Net"] == pytest.approx(296.6e6, rel=0.01)
    assert counts["total"] - counts["goal encoder"] - counts["goal token MLPs"] == pytest.approx(318e6, rel=0.02)
    act = parameter_breakdown(build_policy("mt_act", "paper"))
    # the paper's 122 M is not reached by its listed architecture (see models/mt_act/config.py)
    assert 70e6 < act["total"] - act["goal encoder"] < 80e6


def test_distill_d_rejects_a_chunk_the_unet_cannot_halve() -> None:
    with pytest.raises(ValueError, match="action_chunk=10"):
        DistillDConfig(action_chunk=10)  # three levels halve T twice: T % 4 == 0


def test_mt_act_config_names_bad_fields() -> None:
    with pytest.raises(ValueError, match=r"transformer\.image_tokens='grid'"):
        ACTTransformerConfig(image_tokens="grid")
    with pytest.raises(ValueError, match=r"cvae\.kl_weight=-1"):
        CVAEConfig(kl_weight=-1)


# ----- MT-ACT -------------------------------------------------------------------------------


def test_kl_is_zero_when_posterior_equals_prior_and_positive_otherwise() -> None:
    zeros = torch.zeros(3, 32)
    assert torch.equal(kl_divergence(zeros, zeros), torch.zeros(3))
    mu = torch.tensor([[1.0, 0.0]])
    assert kl_divergence(mu, torch.zeros(1, 2)).item() == pytest.approx(0.5)  # 0.5 * mu^2
    assert kl_divergence(torch.zeros(1, 2), torch.full((1, 2), 1.0)).item() == pytest.approx(np.e - 2.0)


def test_mt_act_kl_term_is_zero_at_init_because_posterior_starts_at_the_prior() -> None:
    policy = build_tiny("mt_act")
    _, logs = policy.compute_loss(make_play_batch(policy.cfg))
    assert logs["loss_kl"] == 0.0 and logs["loss"] == pytest.approx(logs["loss_l1"])


def test_feature_map_tokens_match_resnet18_downsampling() -> None:
    assert [feature_map_side(s) for s in (224, 84, 96, 64, 32)] == [7, 3, 3, 2, 1]
    policy = build_tiny("mt_act")
    x = torch.zeros(2, 3, 64, 64)
    assert policy.static_encoder(x).shape == (2, 4, 32)  # 64 px -> 2 x 2 cells
    assert policy.n_tokens == 2 + 1 + 4 + 1


@pytest.mark.parametrize("tokens", ["feature_map", "pooled"])
def test_mt_act_predicts_chunks_for_language_and_image_goals(tokens: str) -> None:
    cfg = tiny_act()
    t = dataclasses.replace(cfg.transformer, image_tokens=tokens)
    policy = MTACTPolicy(dataclasses.replace(cfg, transformer=t))
    policy.eval()
    batch = make_train_batch(policy.cfg, 3, lang=True)
    for goal in (Goal(lang=batch.lang), Goal(rgb_static=batch.goal_rgb_static)):
        a = policy.predict_actions(batch.obs, goal)
        assert a.shape == (3, 10, 7) and a.abs().max() <= 1.0


def test_mt_act_inference_uses_the_prior_mean_and_ignores_noise() -> None:
    policy = build_tiny("mt_act").eval()
    b = make_train_batch(policy.cfg, 2, lang=True)
    goal = Goal(lang=b.lang)
    a1 = policy.predict_actions(b.obs, goal, noise=torch.randn(2, 10, 7))
    a2 = policy.predict_actions(b.obs, goal, noise=torch.randn(2, 10, 7))
    with torch.no_grad():
        state, _ = policy._state_tokens(b.obs)
        memory = policy._encode(torch.zeros(2, 32), policy._goal_lang_token(b.lang), state)
        manual = policy.transformer.decode(memory)
    assert torch.equal(a1, a2) and torch.allclose(a1, manual.clamp(-1, 1))


def test_mt_act_mgf_switch_adds_the_mdt_head_and_its_loss() -> None:
    off = build_tiny("mt_act")
    on = build_tiny("mt_act", mgf=dataclasses.replace(tiny_act().mgf, enabled=True))
    assert off.mgf is None and on.mgf is not None
    _, logs_off = off.compute_loss(make_play_batch(off.cfg))
    loss, logs_on = on.compute_loss(make_play_batch(on.cfg))
    assert "loss_mgf" not in logs_off and logs_on["loss_mgf"] > 0
    loss.backward()
    assert on.mgf.latent_proj.weight.grad.abs().sum() > 0
    assert on.transformer.encoder[0].attn.qkv.weight.grad.abs().sum() > 0  # MGF shapes the latent


def test_mt_act_loss_without_language_batch_and_gradients_reach_every_part() -> None:
    policy = build_tiny("mt_act")
    loss, _ = policy.compute_loss(make_play_batch(policy.cfg, with_lang=False))
    assert loss.ndim == 0
    loss, _ = policy.compute_loss(make_play_batch(policy.cfg))
    loss.backward()
    for part in ("static_encoder", "gripper_encoder", "goal_encoder", "goal_img_mlp", "goal_lang_mlp",
                 "proprio_encoder", "latent_in", "cvae", "transformer"):
        grads = [p.grad for p in getattr(policy, part).parameters()]
        assert any(g is not None and g.abs().sum() > 0 for g in grads), part


# ----- Distill-D ----------------------------------------------------------------------------


def test_unet_keeps_the_chunk_shape_and_uses_the_condition() -> None:
    net = ConditionalUnet1D(7, 12, down_dims=(16, 32, 64), step_embed_dim=16)
    x, c_noise = torch.randn(3, 8, 7), torch.randn(3)
    cond = torch.randn(3, 12)
    out = net(x, c_noise, cond)
    assert out.shape == (3, 8, 7)
    assert not torch.allclose(out, net(x, c_noise, cond + 1.0))
    assert not torch.allclose(out, net(x, c_noise + 1.0, cond))


def test_distill_d_predicts_chunks_of_eight_deterministically_given_noise() -> None:
    policy = build_tiny("distill_d").eval()
    b = make_train_batch(policy.cfg, 3, lang=True)
    noise = torch.randn(3, 8, 7)
    for goal in (Goal(lang=b.lang), Goal(rgb_static=b.goal_rgb_static)):
        a = policy.predict_actions(b.obs, goal, noise=noise)
        assert a.shape == (3, 8, 7) and a.abs().max() <= 1.0
        assert torch.equal(a, policy.predict_actions(b.obs, goal, noise=noise))


def test_distill_d_condition_is_static_gripper_goal_then_proprio() -> None:
    policy = build_tiny("distill_d")
    assert policy.cfg.global_cond_dim == 32 + 32 + 32 + 15
    cond = policy._cond(torch.arange(79.0)[None], torch.full((1, 32), -1.0))
    assert cond[0, :64].tolist() == list(range(64)) and (cond[0, 64:96] == -1).all()
    assert cond[0, 96:].tolist() == list(range(64, 79))


# ----- both ---------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["mt_act", "distill_d"])
def test_loss_decreases_when_overfitting_one_tiny_batch(name: str) -> None:
    policy = build_tiny(name)
    batch = make_play_batch(policy.cfg, b=4)

    def fixed_loss() -> float:
        policy.eval()  # no augmentation; the same noise levels / z draws each time
        torch.manual_seed(123)
        with torch.no_grad():
            loss = float(policy.compute_loss(batch)[0])
        policy.train()
        return loss

    before = fixed_loss()
    opt = torch.optim.Adam(policy.parameters(), lr=2e-3)
    for step in range(40):
        torch.manual_seed(step)
        loss, _ = policy.compute_loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = fixed_loss()
    assert after < 0.7 * before, (before, after)


@pytest.mark.parametrize("name", ["mt_act", "distill_d"])
def test_state_dict_round_trip_gives_identical_actions(name: str) -> None:
    a = build_tiny(name, seed=0)
    a.set_normalization({"robot_obs": {"mean": [0.5] * 15, "std": [2.0] * 15}})
    b = build_tiny(name, seed=1)
    b.load_state_dict(a.state_dict())
    a.eval(), b.eval()
    batch = make_train_batch(a.cfg, 2, lang=True)
    noise = torch.randn(2, a.cfg.action_chunk, 7)
    for goal in (Goal(lang=batch.lang), Goal(rgb_static=batch.goal_rgb_static)):
        assert torch.equal(a.predict_actions(batch.obs, goal, noise), b.predict_actions(batch.obs, goal, noise))
    assert torch.equal(b.robot_obs_std, torch.full((15,), 2.0))


@pytest.mark.parametrize("name", ["mt_act", "distill_d"])
def test_set_normalization_rejects_wrong_length_statistics(name: str) -> None:
    with pytest.raises(ValueError, match="proprio_dim=15"):
        build_tiny(name).set_normalization({"robot_obs": {"mean": [0.0] * 3, "std": [1.0] * 3}})


# ----- platform integration -----------------------------------------------------------------


def test_finalize_takes_chunk_from_the_model_and_default_foresight_without_mgf() -> None:
    from platform.benchmarks import finalize
    from platform.config import load_config

    dd = finalize(load_config("configs/playtable_smoke.yaml", ["policy=distill_d"]))
    assert isinstance(dd.model, DistillDConfig)
    assert (dd.data.calvin.action_chunk, dd.data.calvin.foresight) == (8, 3)
    act = finalize(load_config("configs/playtable_smoke.yaml", ["policy=mt_act", "model.mgf.foresight=5"]))
    assert (act.data.calvin.action_chunk, act.data.calvin.foresight) == (10, 5)


def test_evaluation_runs_chunks_of_eight_without_overrunning_the_step_budget() -> None:
    from platform.config.playtable import PlayTableConfig
    from platform.eval.chains import generate_chains
    from platform.eval.protocol import run_chains
    from platform.eval.workers import ChainWorker, WorkerPool

    executed: list[int] = []

    class RecordingWorker(ChainWorker):
        def run_chunk(self, actions, max_steps):
            out = super().run_chunk(actions, max_steps)
            executed.append(out[2])
            return out

    def still(obs, texts, noise):
        assert noise.shape[1:] == (8, 7)  # the protocol draws noise of the model's chunk shape
        out = np.zeros((len(texts), 8, 7), dtype=np.float32)
        out[..., 6] = 1.0
        return out

    env = PlayTableConfig(image_size_static=32, image_size_gripper=32)
    pool = WorkerPool(lambda: (env,), 1, use_ray=False, worker_cls=RecordingWorker)
    out = run_chains(generate_chains(1, 5, seed=0), pool, still, (8, 7), lambda t: t, 30, 10, 0, progress=False)
    assert executed == [8, 8, 8, 6] and out["metrics"]["eval/env_steps"] == 30


def test_baselines_sweep_lists_five_joint_variants_with_their_policies() -> None:
    from platform.config import config_layers
    from platform.sweep.spec import load_sweep, variant_settings
    from platform.sweep.trials import plan_trials, trial_config

    spec = load_sweep("sweeps/baselines.yaml")
    layers = config_layers(spec.base)
    plans = plan_trials(spec, layers, "sweeps/baselines.yaml")
    names = [p.params["variant"] for p in plans]
    assert names == ["mdt", "mdt_mgf_cla", "mt_act", "mt_act_mgf", "distill_d"]
    cfgs = {n: trial_config(layers, {"variant": n}, 0, "s", variant_settings(spec)) for n in names}
    assert [cfgs[n].policy for n in names] == ["mdt", "mdt", "mt_act", "mt_act", "distill_d"]
    assert not cfgs["mdt"].model.mgf.enabled and not cfgs["mdt"].model.cla.enabled
    assert cfgs["mdt_mgf_cla"].model.mgf.enabled and cfgs["mdt_mgf_cla"].model.cla.enabled
    assert cfgs["mt_act_mgf"].model.mgf.enabled and not cfgs["mt_act"].model.mgf.enabled
    assert cfgs["distill_d"].data.calvin.action_chunk == 8


def test_variants_params_are_validated_with_clear_errors(tmp_path) -> None:
    import yaml

    from platform.config import ConfigError
    from platform.sweep.cli import main
    from platform.sweep.spec import load_sweep

    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump({"name": "b", "base": "configs/playtable_smoke.yaml",
                                    "params": {"variant": {"variants": {"x": "policy=mdt"}}}}))
    with pytest.raises(ConfigError, match=r"params\.variant\.variants needs a mapping"):
        load_sweep(path)
    path.write_text(yaml.safe_dump({"name": "b", "base": "configs/playtable_smoke.yaml",
                                    "params": {"variant": {"variants": {"x": {"model.mgf.enabld": True}}}}}))
    assert main([str(path), "--dry-run"]) == 2  # the bad key inside a variant stops the sweep


def test_baselines_sweep_dry_run_lists_every_trial() -> None:
    import subprocess
    import sys

    from platform.paths import PROJECT_ROOT

    out = subprocess.run([sys.executable, "-m", "platform.sweep", "sweeps/baselines.yaml", "--dry-run"],
                         capture_output=True, text=True, cwd=PROJECT_ROOT, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "5 trials" in out.stdout and "variant=mt_act_mgf" in out.stdout
    assert "policy=distill_d" in out.stdout


@pytest.mark.slow
@pytest.mark.parametrize("name", ["mt_act", "distill_d"])
def test_platform_train_runs_a_baseline_and_its_checkpoint_alone_acts(name: str, tmp_path_factory) -> None:
    from platform.benchmarks import finalize
    from platform.checkpoint import load_policy
    from platform.config import load_config
    from platform.train import train
    from tests.fixtures.calvin_official import write_official_calvin_split

    root = tmp_path_factory.mktemp("calvin")
    write_official_calvin_split(root, image_size=32, gripper_size=32, validation=False)
    sets = [f"policy={name}", "data.benchmark=calvin", f"data.calvin.path={root}",
            "model.image_size_static=32", "model.image_size_gripper=32", "model.aug_shift_static=2",
            "model.aug_shift_gripper=2", "train.max_steps=3", "train.batch_vis=4", "train.batch_lang=2",
            "train.checkpoint_every=3", "train.log_every=1", "train.warmup_steps=1"]
    if name == "mt_act":
        sets += ["model.mgf.enabled=true", "model.mgf.image_size=32", "model.mgf.patch_size=8"]
    cfg = finalize(load_config(None, sets))
    ckpt = train(cfg, tmp_path_factory.mktemp("run"))
    policy, saved = load_policy(ckpt)
    assert saved.policy == name and type(policy) is REGISTRY[name].policy_cls
    t = policy.cfg.action_chunk
    b = make_train_batch(policy.cfg, 2, lang=True)
    a = policy.predict_actions(b.obs, Goal(lang=b.lang), noise=torch.zeros(2, t, 7))
    assert a.shape == (2, t, 7) and torch.isfinite(a).all()
