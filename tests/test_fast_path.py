"""The fast path (models.config.FastPathConfig, models/fastpath.py, fused AdamW, the data loader)
changes the speed, not the function: its outputs agree with the plain path's, and the sampling
loop never waits for the device between steps."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from models.config import FastPathConfig
from models.diffusion.action_diffusion import sample_actions_prepared, sampling_sigmas
from models.diffusion.config import DiffusionConfig
from models.diffusion.sampling import SAMPLERS, SCHEDULES, sample
from models.encoders.resnet import ResNet18, preprocess_images, random_shift, shift_uint8
from models.mdt.mdtv import MDTVPolicy
from models.mdt.policy import MDTPolicy
from models.policy import Goal
from tests.test_mdtv import tiny_config as tiny_mdtv_config
from tests.test_models_mdt import INSTR, make_obs, make_play_batch, tiny_config

pytestmark = pytest.mark.usefixtures("torch_one_thread")


def _pair(make, cfg, **fast):
    """Two policies of cfg with the same weights: plain (precompute off) and with `fast` switches."""
    torch.manual_seed(0)
    plain = make(dataclasses.replace(cfg, fast=FastPathConfig(precompute=False))).eval()
    other = make(dataclasses.replace(cfg, fast=FastPathConfig(**fast))).eval()
    other.load_state_dict(plain.state_dict())
    return plain, other


def _act(pol, b: int = 3, image_goal: bool = False) -> torch.Tensor:
    obs = make_obs(pol.cfg, b, seed=1)
    goal = Goal(rgb_static=make_obs(pol.cfg, b, seed=2).rgb_static) if image_goal else Goal(lang=INSTR[:b])
    noise = torch.randn(b, pol.cfg.action_chunk, pol.cfg.action_dim, generator=torch.Generator().manual_seed(4))
    return pol.predict_actions(obs, goal, noise)


@pytest.mark.parametrize("sampler", sorted(SAMPLERS))
@pytest.mark.parametrize("schedule", SCHEDULES)
def test_precomputed_decoder_work_gives_the_plain_samplers_actions(sampler: str, schedule: str) -> None:
    cfg = tiny_config()
    cfg = dataclasses.replace(cfg, diffusion=dataclasses.replace(cfg.diffusion, sampler=sampler, schedule=schedule,
                                                                   sampling_steps=4))
    plain, fast = _pair(MDTPolicy, cfg, precompute=True)
    for b in (1, 3):
        # rounding only; Heun's corrector amplifies it (7.9e-5 at B=3 on an AVX-512 EPYC core)
        assert torch.allclose(_act(plain, b), _act(fast, b), rtol=0, atol=2e-4)


@pytest.mark.parametrize("variant", ["mdtv", "encoder_free", "noise_token", "authors_quirks"])
def test_precompute_agrees_for_mdtv_and_the_decoder_ablations(variant: str) -> None:
    make, cfg = MDTPolicy, tiny_config()
    t = cfg.transformer
    if variant == "mdtv":
        make, cfg = MDTVPolicy, tiny_mdtv_config()
    elif variant == "encoder_free":
        cfg = dataclasses.replace(cfg, transformer=dataclasses.replace(t, architecture="encoder_free"))
    elif variant == "noise_token":  # the context depends on sigma: the plain loop runs, same actions
        cfg = dataclasses.replace(cfg, transformer=dataclasses.replace(t, noise_conditioning="token"))
    else:
        cfg = dataclasses.replace(cfg, transformer=dataclasses.replace(
            t, causal_cross_attention=True, action_pos_emb=False, adaln_zero_init=False, adaln_modulation="authors"))
    plain, fast = _pair(make, cfg, precompute=True)
    assert torch.allclose(_act(plain), _act(fast), rtol=0, atol=1e-5)
    assert torch.allclose(_act(plain, image_goal=True), _act(fast, image_goal=True), rtol=0, atol=1e-5)


def _packing_pair(monkeypatch, make=MDTPolicy, cfg=None):
    """The plain path (precompute off) and a policy with the same weights on precompute and
    packing, every linear of the transformer packed (the threshold lowered to 1), adaLN-Zero off
    so that the gated paths carry signal."""
    import models.fastpath as fastpath

    monkeypatch.setattr(fastpath, "PACK_MIN_WEIGHTS", 1)
    cfg = cfg or tiny_config()
    cfg = dataclasses.replace(cfg, transformer=dataclasses.replace(cfg.transformer, adaln_zero_init=False))
    return _pair(make, cfg, precompute=True, packed_linear=True)


@pytest.mark.parametrize("variant", ["mdt", "mdtv"])
def test_packed_linears_give_the_unpacked_actions(monkeypatch, variant: str) -> None:
    from models.fastpath import _PACKED, PackedLinear, packed_linears

    make, cfg = (MDTVPolicy, tiny_mdtv_config()) if variant == "mdtv" else (MDTPolicy, tiny_config())
    unpacked, packed = _packing_pair(monkeypatch, make, cfg)
    for b in (1, 3):
        assert torch.allclose(_act(unpacked, b), _act(packed, b), rtol=0, atol=1e-5)  # rounding only
    assert packed.transformer in _PACKED and unpacked.transformer not in _PACKED  # the switch acted
    assert torch.allclose(_act(unpacked, image_goal=True), _act(packed, image_goal=True), rtol=0, atol=1e-5)
    copy = packed_linears(packed.transformer)
    assert copy is not packed.transformer
    assert not any(type(m) is torch.nn.Linear for m in copy.modules())  # every linear went packed
    assert any(isinstance(m, PackedLinear) for m in copy.modules())
    # the policy itself is untouched: plain nn.Linear modules, the same state_dict keys
    assert not any(isinstance(m, PackedLinear) for m in packed.modules())
    assert packed.state_dict().keys() == unpacked.state_dict().keys()
    assert copy.action_out.weight is packed.transformer.action_out.weight  # shared, not copied


def test_packed_actions_follow_weight_updates_and_loads(monkeypatch) -> None:
    unpacked, packed = _packing_pair(monkeypatch)
    before = _act(packed)
    with torch.no_grad():  # an optimiser step updates the weights in place: same storage
        for p in packed.transformer.parameters():
            p.mul_(1.5)
    unpacked.load_state_dict(packed.state_dict())
    after = _act(packed)
    assert not torch.allclose(before, after, atol=1e-3)
    assert torch.allclose(_act(unpacked), after, rtol=0, atol=1e-5)
    torch.manual_seed(7)
    other = MDTPolicy(packed.cfg).eval()
    packed.load_state_dict(other.state_dict())
    unpacked.load_state_dict(other.state_dict())
    assert torch.allclose(_act(unpacked), _act(packed), rtol=0, atol=1e-5)


def test_a_packed_policy_pickles_and_acts_the_same(monkeypatch) -> None:
    import pickle

    _, packed = _packing_pair(monkeypatch)
    first = _act(packed)  # builds the packed copy
    again = pickle.loads(pickle.dumps(packed))
    assert torch.equal(_act(again), first)


def test_packing_applies_only_to_fp32_eager_inference_on_the_cpu(monkeypatch) -> None:
    import models.fastpath as fastpath
    from models.fastpath import packed_linears, packs_linears

    fast, x = FastPathConfig(), torch.zeros(2, 3)
    with torch.no_grad():
        assert packs_linears(fast, x)
        assert not packs_linears(FastPathConfig(packed_linear=False), x)
        assert not packs_linears(FastPathConfig(compile="default"), x)
        assert not packs_linears(fast, x.bfloat16())
        with torch.autocast("cpu", dtype=torch.bfloat16):
            assert not packs_linears(fast, x)
    assert not packs_linears(fast, x)  # autograd on: training or a gradient through the actions
    tf = MDTPolicy(tiny_config()).transformer
    assert packed_linears(tf) is tf  # no layer reaches 512 x 512: nothing is packed
    monkeypatch.setattr(fastpath, "PACK_MIN_WEIGHTS", 1)
    tf.eval()
    copy = packed_linears(tf)
    assert copy is not tf and packed_linears(tf) is copy  # cached
    tf.train()
    assert packed_linears(tf) is not copy  # a mode change rebuilds


class NoDeviceRead(torch.Tensor):
    """A tensor that fails the test when its value is read on the host (a device sync on a GPU)."""

    READS = {torch.Tensor.item, torch.Tensor.tolist, torch.Tensor.__bool__, torch.Tensor.__float__,
             torch.Tensor.cpu, torch.Tensor.numpy, torch.Tensor.__int__}

    @classmethod
    def __torch_function__(cls, func, types, args=(), kwargs=None):  # noqa: ANN001, ANN206
        if func in cls.READS:
            raise AssertionError(f"the sampling loop read a device value ({func.__name__})")
        return super().__torch_function__(func, types, args, kwargs or {})


@pytest.mark.parametrize("sampler", sorted(SAMPLERS))
def test_the_sampling_loop_never_reads_the_device_between_steps(sampler: str) -> None:
    cfg = DiffusionConfig(sampler=sampler, sampling_steps=5)
    cpu = sampling_sigmas(cfg, "cpu")
    sigmas, host = cpu.as_subclass(NoDeviceRead), cpu.tolist()
    noise = torch.randn(2, 10, 7).as_subclass(NoDeviceRead)

    def prepare(c_noise: torch.Tensor):
        return lambda x_in, i: 0.5 * x_in + c_noise[i]  # any network of (c_in x, level i)

    out = sample_actions_prepared(cfg, prepare, noise, sigmas, host)
    assert out.shape == (2, 10, 7)
    if sampler in ("ddim", "euler"):  # these never branch on sigma: the plain loop reads nothing
        sample(sampler, lambda x, s: 0.5 * x, noise * sigmas[0], sigmas)


def test_channels_last_changes_the_memory_format_not_the_outputs() -> None:
    torch.manual_seed(0)
    a = ResNet18(32, base_width=8, channels_last=True)
    b = ResNet18(32, base_width=8, channels_last=False)
    b.load_state_dict(a.state_dict())
    assert a.stem[0].weight.is_contiguous(memory_format=torch.channels_last)
    assert b.stem[0].weight.is_contiguous()
    x = torch.randint(0, 256, (2, 32, 32, 3), dtype=torch.uint8)
    assert torch.allclose(a(x), b(x), atol=1e-5)
    plain, other = _pair(MDTPolicy, tiny_config(), precompute=True, channels_last=False)
    assert torch.allclose(_act(plain), _act(other), atol=1e-5)


def test_bf16_inference_stays_close_to_fp32_and_cuda_graphs_are_ignored_on_the_cpu() -> None:
    plain, bf16 = _pair(MDTPolicy, tiny_config(), inference_dtype="bfloat16")
    a, b = _act(plain), _act(bf16)
    assert b.dtype == torch.float32 and (a - b).abs().mean() < 5e-2
    precomputed, graphs = _pair(MDTPolicy, tiny_config(), cuda_graphs=True)
    precomputed.cfg = dataclasses.replace(graphs.cfg, fast=FastPathConfig())
    assert torch.equal(_act(precomputed), _act(graphs))


def test_fast_switches_apply_at_evaluation_except_the_memory_format() -> None:
    from platform.evaluate import eval_time_keys

    keys = eval_time_keys(tiny_config())
    assert {"model.fast.precompute", "model.fast.packed_linear", "model.fast.compile",
            "model.fast.cuda_graphs", "model.fast.inference_dtype"} <= keys
    assert "model.fast.channels_last" not in keys
    with pytest.raises(ValueError, match="fast.compile"):
        FastPathConfig(compile="fastest")


def test_fused_adamw_takes_the_same_steps_as_the_default_adamw() -> None:
    from platform.module import adamw_impl

    torch.manual_seed(0)
    a = MDTPolicy(tiny_config()).train()
    b = MDTPolicy(tiny_config()).train()
    b.load_state_dict(a.state_dict())
    pa, pb = [p for p in a.parameters() if p.requires_grad], [p for p in b.parameters() if p.requires_grad]
    assert adamw_impl(pa, True) == {"fused": True} and adamw_impl(pa, False) == {}
    opts = [torch.optim.AdamW(p, lr=1e-3, betas=(0.9, 0.9), weight_decay=0.05, **adamw_impl(p, f))
            for p, f in ((pa, True), (pb, False))]
    batch = make_play_batch(tiny_config(), b=2)
    for step in range(3):
        for pol, opt in zip((a, b), opts, strict=True):
            torch.manual_seed(step)
            loss, _ = pol.compute_loss(batch)
            opt.zero_grad()
            loss.backward()
            opt.step()
    for x, y in zip(pa, pb, strict=True):
        assert torch.allclose(x, y, rtol=1e-4, atol=1e-5)  # within 1 % of one step (lr 1e-3)


@pytest.mark.slow
def test_compiled_networks_give_the_eager_outputs(monkeypatch) -> None:
    plain, comp = _pair(MDTPolicy, tiny_config(), compile="default")
    assert torch.allclose(_act(plain), _act(comp), atol=1e-4)  # inductor, as users run it
    # the training graphs through dynamo and AOTAutograd without inductor's code generation
    # (minutes on 2 cores): what the switch changes in training is the capture, not the kernels
    compile_ = torch.compile
    monkeypatch.setattr(torch, "compile", lambda fn, mode=None, dynamic=None: compile_(fn, backend="aot_eager",
                                                                                        dynamic=dynamic))
    plain, comp = _pair(MDTPolicy, tiny_config(), compile="default")
    batch = make_play_batch(tiny_config(), b=2)
    losses = []
    for pol in (plain, comp):
        pol.train()
        torch.manual_seed(3)
        losses.append(pol.compute_loss(batch)[0])
    assert torch.allclose(losses[0], losses[1], rtol=1e-4, atol=1e-5)


class _Steps:
    """A picklable stand-in for PlayBatchSampler: batch(step) tells which step it was."""

    def batch(self, step: int) -> dict:
        arr = {k: np.full((1, 2, 2, 3), step, dtype=np.uint8) for k in ("rgb_static", "rgb_gripper", "goal_rgb_static",
                                                                         "future_rgb_static", "future_rgb_gripper")}
        return {"vis": {**arr, "robot_obs": np.zeros((1, 15), np.float32), "actions": np.zeros((1, 10, 7), np.float32),
                        "lang_text": [""]}, "lang": None}


def test_dataloader_workers_make_each_step_once_and_in_order() -> None:
    from platform.module import StepBatches

    loader = torch.utils.data.DataLoader(StepBatches(_Steps(), 3, 11), batch_size=None, num_workers=2,
                                         prefetch_factor=2)
    assert [int(b.vis.obs.rgb_static[0, 0, 0, 0]) for b in loader] == list(range(3, 11))


@pytest.mark.parametrize(("size", "pad"), [(32, 2), (24, 3), (96, 4), (64, 3)])
def test_shifting_the_raw_pixels_gives_the_normalised_shift_bit_for_bit(size: int, pad: int) -> None:
    x = torch.randint(0, 256, (5, size, size, 3), dtype=torch.uint8)
    torch.manual_seed(7)
    before = random_shift(preprocess_images(x), pad)
    torch.manual_seed(7)
    after = preprocess_images(shift_uint8(x, pad))
    assert torch.equal(before, after)
    assert after.is_contiguous(memory_format=torch.channels_last)  # what the convolutions take
    assert shift_uint8(x, 0) is x
    with pytest.raises(ValueError, match="uint8"):
        shift_uint8(x.float(), pad)


def _loss_and_grads(pol, batch):
    torch.manual_seed(3)
    pol.zero_grad()
    loss, _ = pol.compute_loss(batch)
    loss.backward()
    return loss.detach(), [p.grad.clone() for p in pol.parameters() if p.grad is not None]


def _recording(image_fn, seen: list):
    """`image_fn` (a CameraProprioPolicy._image) that also keeps every image batch it returns."""

    def record(self, images, size, pad):
        out = image_fn(self, images, size, pad)
        seen.append(out.detach().clone())
        return out

    return record


@pytest.mark.parametrize("policy", ["mdt", "mdtv", "mt_act", "distill_d"])
def test_policies_train_on_the_raw_pixel_shift_as_before(monkeypatch, policy: str) -> None:
    from benchmarks.raw_shift import normalise_then_shift
    from models.distill_d.policy import DistillDPolicy
    from models.mt_act.policy import MTACTPolicy
    from models.policy import CameraProprioPolicy
    from tests import test_baselines

    make, cfg, batch_of = {
        "mdt": (MDTPolicy, tiny_config(), make_play_batch),
        "mdtv": (MDTVPolicy, tiny_mdtv_config(), make_play_batch),
        "mt_act": (MTACTPolicy, test_baselines.tiny_act(), test_baselines.make_play_batch),
        "distill_d": (DistillDPolicy, test_baselines.tiny_dd(), test_baselines.make_play_batch),
    }[policy]
    torch.manual_seed(0)
    pol = make(cfg).train()
    batch = batch_of(cfg, 3)
    images, old_images = [], []
    monkeypatch.setattr(CameraProprioPolicy, "_image", _recording(CameraProprioPolicy._image, images))
    loss, grads = _loss_and_grads(pol, batch)
    monkeypatch.setattr(CameraProprioPolicy, "_image", _recording(normalise_then_shift, old_images))
    old_loss, old_grads = _loss_and_grads(pol, batch)
    # what the networks receive is the same, value for value (the same integer offsets, the same
    # normalisation of the same pixels): this is where an off-by-one shift would show
    assert len(images) == len(old_images) > 0
    assert all(torch.equal(a, b) for a, b in zip(images, old_images, strict=True))
    # ...but the new path's batches are channels-last where the old ones were NCHW, so a network
    # that does not convert them (MDT-V's patch embedding) runs other convolution kernels, which
    # sum in another order: equal up to fp32 rounding, whose size depends on the CPU's ISA (on
    # AVX2 the gradients differed where AVX-512 gave equal bits). rtol 1e-4 is ~100x the
    # reorder error of these sums and far below what a different image would change (O(1)).
    assert len(grads) == len(old_grads) > 0
    torch.testing.assert_close(loss, old_loss, rtol=1e-5, atol=1e-6)
    for a, b in zip(grads, old_grads, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5 * float(b.abs().max()) + 1e-8)
