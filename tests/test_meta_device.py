"""GPU readiness without a GPU: every registered policy's training step (compute_loss, then
backward) and sampling (predict_actions) run with the model and its inputs on the `meta` device.

A model built on the CPU and moved with `.to("meta")` keeps only its registered parameters and
buffers on meta, so any tensor the code makes on the CPU at run time (a `torch.zeros(n)` without
`device=`, an unregistered tensor attribute) meets a meta tensor and fails with "not on the
expected device", as it would meet a CUDA tensor on a GPU; reading a value (`.item()`, numpy)
fails too. Meta tensors hold no data and do no arithmetic, so only devices and shapes are
checked here, and the file takes seconds.

Not covered: the CLIP towers (they need local weights), bf16 autocast (no autocast on meta),
CUDA graphs and torch.compile (GPU and compiler paths), data-parallel sample shards (their
generators live on a real device).
"""

from __future__ import annotations

import dataclasses

import pytest
import torch

from models.diffusion.sampling import SAMPLERS, SCHEDULES
from models.policy import Goal, Observation, PlayBatch, TrainBatch
from models.registry import REGISTRY
from tests.test_baselines import tiny_act, tiny_dd
from tests.test_mdtv import tiny_config as tiny_mdtv
from tests.test_models_mdt import INSTR
from tests.test_models_mdt import tiny_config as tiny_mdt

META = torch.device("meta")
B = 2  # windows per part (vis, lang) and environments per sampling call

pytestmark = pytest.mark.usefixtures("torch_one_thread")
R = dataclasses.replace


def _mdt_quirks():
    """The authors' switches (docs/reference_impl.md) and the slow reference paths, together."""
    c = tiny_mdt()
    return tiny_mdt(
        transformer=R(c.transformer, causal_cross_attention=True, action_pos_emb=False,
                      adaln_zero_init=False, adaln_modulation="authors"),
        encoder=R(c.encoder, pooling="avg"), mgf=R(c.mgf, norm_pixel_loss=False),
        cache_encoder=False, fuse_batches=False)


# family -> (registry name, tiny config): each preset family's code paths at a tiny size
FAMILIES = {
    "mdt resnet goal, CLA, MGF": ("mdt", tiny_mdt),
    "mdt shared goal, no CLA, no MGF": ("mdt", lambda: tiny_mdt(
        encoder=R(tiny_mdt().encoder, goal_encoder="shared"), cla=R(tiny_mdt().cla, enabled=False),
        mgf=R(tiny_mdt().mgf, enabled=False))),
    "mdt encoder_free": ("mdt", lambda: tiny_mdt(
        transformer=R(tiny_mdt().transformer, architecture="encoder_free"))),
    "mdt noise token": ("mdt", lambda: tiny_mdt(
        transformer=R(tiny_mdt().transformer, noise_conditioning="token"))),
    "mdt authors' quirks": ("mdt", _mdt_quirks),
    "mdt action_free": ("mdt", lambda: tiny_mdt(action_free=True)),
    "mdt precomputed language": ("mdt", lambda: tiny_mdt(
        encoder=R(tiny_mdt().encoder, lang_encoder="precomputed"))),
    "mdtv shared goal, MAP": ("mdtv", tiny_mdtv),
    "mdtv resnet goal, token CLA": ("mdtv", lambda: tiny_mdtv(
        encoder=R(tiny_mdtv().encoder, goal_encoder="resnet"), cla_pooling="token")),
    "mt_act": ("mt_act", tiny_act),
    "mt_act with MGF": ("mt_act", lambda: tiny_act(mgf=R(tiny_act().mgf, enabled=True))),
    "distill_d": ("distill_d", tiny_dd),
}


def meta_policy(name: str, cfg):
    """The policy built on the CPU, then every parameter and buffer moved to meta."""
    if hasattr(cfg, "diffusion"):  # two denoising steps reach every op of the loop
        cfg = R(cfg, diffusion=R(cfg.diffusion, sampling_steps=2))
    torch.manual_seed(0)
    policy = REGISTRY[name].policy_cls(cfg)
    if cfg.encoder.lang_encoder == "precomputed":  # its table is filled from a dataset
        policy.set_lang_embeddings(INSTR, torch.randn(len(INSTR), cfg.encoder.lang_dim))
    return policy.to(META)


def images(size: int) -> torch.Tensor:
    return torch.empty(B, size, size, 3, dtype=torch.uint8, device=META)


def observation(cfg) -> Observation:
    return Observation(rgb_static=images(cfg.image_size_static), rgb_gripper=images(cfg.image_size_gripper),
                       robot_obs=torch.empty(B, cfg.proprio_dim, device=META))


def train_batch(cfg, lang: bool) -> TrainBatch:
    obs = observation(cfg)
    return TrainBatch(obs=obs, actions=torch.empty(B, cfg.action_chunk, cfg.action_dim, device=META),
                      goal_rgb_static=images(cfg.image_size_static),
                      future_rgb_static=images(cfg.image_size_static),
                      future_rgb_gripper=torch.empty_like(obs.rgb_gripper),
                      lang=INSTR[:B] if lang else None)


def play_batch(cfg) -> PlayBatch:
    return PlayBatch(vis=train_batch(cfg, lang=False), lang=train_batch(cfg, lang=True))


def test_every_registered_policy_has_a_family_here():
    assert {name for name, _ in FAMILIES.values()} == set(REGISTRY)


@pytest.mark.parametrize("family", FAMILIES)
def test_a_training_step_runs_on_the_meta_device(family):
    name, make = FAMILIES[family]
    policy = meta_policy(name, make())
    policy.train()
    loss, logs = policy.compute_loss(play_batch(policy.cfg))
    assert loss.device == META and loss.shape == () and "loss" in logs
    loss.backward()
    grads = [p.grad for p in policy.parameters() if p.requires_grad]
    assert any(g is not None for g in grads)
    assert all(g.device == META for g in grads if g is not None)


# sampling differs by goal encoder, architecture and policy, not by the training-only switches
SAMPLING_FAMILIES = [f for f in FAMILIES if f not in ("mdt action_free", "mt_act with MGF")]


@pytest.mark.parametrize("family", SAMPLING_FAMILIES)
def test_sampling_runs_on_the_meta_device_for_image_and_language_goals(family):
    name, make = FAMILIES[family]
    policy = meta_policy(name, make())
    policy.eval()
    cfg = policy.cfg
    for goal in (Goal(rgb_static=images(cfg.image_size_static)), Goal(lang=INSTR[:B])):
        out = policy.predict_actions(observation(cfg), goal)
        assert out.device == META and out.shape == (B, cfg.action_chunk, cfg.action_dim)


@pytest.fixture(scope="module")
def sampling_mdt():
    return meta_policy("mdt", tiny_mdt()).eval()


@pytest.mark.parametrize("sampler", SAMPLERS)
def test_every_sampler_and_schedule_runs_on_the_meta_device(sampling_mdt, sampler):
    policy, cfg = sampling_mdt, sampling_mdt.cfg
    # the prepared (indexed) loop and the plain one, each on one of the two schedules
    for precompute, schedule in zip((True, False), SCHEDULES, strict=True):
        cfg.diffusion = R(cfg.diffusion, sampler=sampler, schedule=schedule)
        cfg.fast = R(cfg.fast, precompute=precompute)
        out = policy.predict_actions(observation(cfg), Goal(lang=INSTR[:B]))
        assert out.device == META and out.shape == (B, cfg.action_chunk, cfg.action_dim)


def test_the_meta_device_catches_a_tensor_a_model_makes_on_the_cpu(sampling_mdt):
    """The harness itself: a CPU tensor added inside a module's forward must fail the step."""
    policy = sampling_mdt
    hook = policy.static_encoder.register_forward_hook(
        lambda module, args, out: out + torch.zeros(out.shape[-1]))
    try:
        with pytest.raises(RuntimeError, match="not on the expected device"):
            policy.predict_actions(observation(policy.cfg), Goal(lang=INSTR[:B]))
    finally:
        hook.remove()
