"""Frozen-encoder caches (platform/data/frozen_cache.py, platform/frozen.py): a frozen encoder's
output per dataset frame, built once, equals encoding the frame on the fly; the cache is reused
until the weights, the preprocessing or the frames change; training reads it instead of
running the encoder. Tiny random CLIP and ViT models, a small split in CALVIN's layout."""

from __future__ import annotations

import dataclasses
import pickle

import numpy as np
import pytest
import torch

from models.encoders.resnet import preprocess_images
from models.mdt.mdtv import MDTVPolicy, TokenEncoderConfig
from models.mdt.policy import MDTPolicy
from platform.config.calvin import CalvinDataConfig
from platform.data import keys as K
from platform.data.batching import PlayBatchSampler
from platform.data.calvin import CalvinDataset
from platform.frozen import attach_frozen_caches
from platform.module import to_play_batch
from tests.fixtures.calvin_official import write_official_calvin_split
from tests.test_goal_encoders import clip_config, clip_dir  # noqa: F401  (clip_dir: a fixture)
from tests.test_mdtv import tiny_config as tiny_mdtv_config
from tests.test_models_mdt import tiny_config

pytestmark = pytest.mark.usefixtures("torch_one_thread")


@pytest.fixture(scope="module")
def split(tmp_path_factory) -> dict:
    """A CALVIN-layout split at the tiny configs' image sizes (32 / 24 px)."""
    return write_official_calvin_split(tmp_path_factory.mktemp("calvin"), image_size=32, gripper_size=24,
                                       tactile_size=(8, 6), validation=False)


def _sampler(split: dict, tmp_path) -> PlayBatchSampler:
    """A sampler over the split with its frame cache (and so its frozen caches) under tmp_path."""
    ds = CalvinDataset(CalvinDataConfig(path=str(split["root"]), cache_dir=str(tmp_path / "frames")))
    return PlayBatchSampler(ds, 6, 4, seed=0)


def _clip_policy(clip_dir, **fields) -> MDTPolicy:  # noqa: F811
    torch.manual_seed(0)
    cfg = clip_config(clip_dir, **fields)
    return MDTPolicy(dataclasses.replace(cfg, aug_shift_static=0))


def test_cached_clip_goal_embeddings_equal_on_the_fly_encoding(clip_dir, split, tmp_path) -> None:  # noqa: F811
    pol = _clip_policy(clip_dir)
    sampler = _sampler(split, tmp_path)
    assert attach_frozen_caches(pol, sampler, log=lambda _: None) == ["goal"]
    batch = sampler.batch(3)
    for part in ("vis", "lang"):
        got = batch[part][K.GOAL_EMBEDDING]
        assert got.dtype == np.float16 and got.shape == (len(batch[part][K.FRAME_ID]), pol.cfg.encoder.goal_dim)
        imgs = torch.from_numpy(batch[part][K.GOAL_RGB_STATIC])
        with torch.no_grad():
            want = pol.goal_encoder(preprocess_images(imgs, pol.cfg.image_size_static)).numpy()
        np.testing.assert_allclose(got.astype(np.float32), want, rtol=2e-3, atol=2e-3)  # fp16 storage
    table = sampler.dataset.goal
    assert len(table.frame_ids) == len(sampler.dataset.frame_ids) and table.array.dtype == np.float16


def test_cache_is_reused_and_rebuilt_when_weights_preprocessing_or_frames_change(
    clip_dir, split, tmp_path, tmp_path_factory,  # noqa: F811
) -> None:
    pol = _clip_policy(clip_dir)
    a = _sampler(split, tmp_path)
    attach_frozen_caches(pol, a, log=lambda _: None)
    first = a.dataset.goal.cache_dir
    stamp = (first / "embedding.npy").stat().st_mtime_ns
    b = _sampler(split, tmp_path)
    attach_frozen_caches(_clip_policy(clip_dir), b, log=lambda _: None)
    assert b.dataset.goal.cache_dir == first and (first / "embedding.npy").stat().st_mtime_ns == stamp
    bigger = _sampler(split, tmp_path)
    pol48 = MDTPolicy(dataclasses.replace(clip_config(clip_dir), image_size_static=48, aug_shift_static=0))
    attach_frozen_caches(pol48, bigger, log=lambda _: None)  # another preprocessing: another cache
    assert bigger.dataset.goal.cache_dir != first
    other = write_official_calvin_split(tmp_path_factory.mktemp("calvin2"), image_size=32, gripper_size=24,
                                        tactile_size=(8, 6), validation=False, first_frame=1000)
    c = _sampler(other, tmp_path)  # same cache root, other frames: another cache
    attach_frozen_caches(pol, c, log=lambda _: None)
    assert c.dataset.goal.cache_dir != first


def test_another_clip_checkpoint_gets_its_own_cache(clip_dir, split, tmp_path) -> None:  # noqa: F811
    pol = _clip_policy(clip_dir)
    a = _sampler(split, tmp_path)
    attach_frozen_caches(pol, a, log=lambda _: None)
    with torch.no_grad():
        for p in pol.goal_encoder._frozen.parameters():
            p.add_(0.01)
    pol.goal_encoder._digest = None  # the weights changed in place
    b = _sampler(split, tmp_path)
    attach_frozen_caches(pol, b, log=lambda _: None)
    assert b.dataset.goal.cache_dir != a.dataset.goal.cache_dir


def test_training_loss_with_cached_goals_matches_encoding_them_every_step(clip_dir, split, tmp_path) -> None:  # noqa: F811
    pol = _clip_policy(clip_dir).train()
    sampler = _sampler(split, tmp_path)
    attach_frozen_caches(pol, sampler, log=lambda _: None)
    batch = to_play_batch(sampler.batch(5))
    assert batch.vis.goal_embedding is not None and batch.lang.goal_embedding is not None
    calls = []
    encode = pol.goal_encoder.forward
    pol.goal_encoder.forward = lambda x: (calls.append(len(x)), encode(x))[1]
    torch.manual_seed(7)
    cached, _ = pol.compute_loss(batch)
    assert calls == []  # the frozen tower never ran
    off = dataclasses.replace(pol.cfg, encoder=dataclasses.replace(pol.cfg.encoder, goal_cache="off"))
    pol.cfg = off
    torch.manual_seed(7)
    live, _ = pol.compute_loss(batch)  # same batch, the CLIP tower run on the goal images
    assert calls == [6 + 4]  # vis goals and the lang windows' goals for CLA, one fused pass
    assert torch.allclose(cached, live, rtol=2e-3, atol=1e-4)


def test_mdtv_token_caches_equal_on_the_fly_tokens_for_goals_and_both_cameras(split, tmp_path) -> None:
    torch.manual_seed(0)
    cfg = tiny_mdtv_config(aug_shift_static=0, aug_shift_gripper=0)
    cfg = dataclasses.replace(cfg, token_encoder=dataclasses.replace(cfg.token_encoder, obs_cache="auto"))
    pol = MDTVPolicy(cfg)
    sampler = _sampler(split, tmp_path)
    assert attach_frozen_caches(pol, sampler, log=lambda _: None) == ["goal", "rgb_gripper", "rgb_static"]
    raw = sampler.batch(2)["vis"]
    with torch.no_grad():
        for key, img_key, size in ((K.GOAL_EMBEDDING, K.GOAL_RGB_STATIC, cfg.image_size_static),
                                   (K.RGB_STATIC_EMBEDDING, K.RGB_STATIC, cfg.image_size_static),
                                   (K.RGB_GRIPPER_EMBEDDING, K.RGB_GRIPPER, cfg.image_size_gripper)):
            want = pol.token_encoder(pol._camera_images_eval(torch.from_numpy(raw[img_key]), size)).numpy()
            assert raw[key].shape == want.shape == (6, cfg.token_encoder.n_tokens, cfg.token_encoder.dim)
            np.testing.assert_allclose(raw[key].astype(np.float32), want, rtol=2e-3, atol=2e-3)
    # the policy's state tokens from the cache equal the on-the-fly ones (no shift configured)
    batch = to_play_batch(sampler.batch(2))
    pol.eval()
    with torch.no_grad():
        from_cache = pol._obs_tokens(batch.vis.obs)
        live = pol._obs_tokens(dataclasses.replace(batch.vis.obs, frozen_static=None, frozen_gripper=None))
        assert torch.allclose(from_cache, live, rtol=1e-2, atol=1e-3)


def test_mdtv_observation_tokens_are_not_cached_by_default(split, tmp_path) -> None:
    cfg = tiny_mdtv_config()
    assert cfg.token_encoder.obs_cache == TokenEncoderConfig().obs_cache == "off"
    sampler = _sampler(split, tmp_path)
    assert attach_frozen_caches(MDTVPolicy(cfg), sampler, log=lambda _: None) == ["goal"]
    assert K.RGB_STATIC_EMBEDDING not in sampler.batch(0)["vis"]


def test_trainable_goal_encoders_and_goal_cache_off_cache_nothing(clip_dir, split, tmp_path) -> None:  # noqa: F811
    assert MDTPolicy(tiny_config()).frozen_embedders() == []  # the goal ResNet is trained
    assert _clip_policy(clip_dir, goal_cache="off").frozen_embedders() == []
    sampler = _sampler(split, tmp_path)
    assert attach_frozen_caches(MDTPolicy(tiny_config()), sampler) == []
    assert isinstance(sampler.dataset, CalvinDataset)


def test_a_sampler_with_caches_pickles_for_dataloader_workers(clip_dir, split, tmp_path) -> None:  # noqa: F811
    sampler = _sampler(split, tmp_path)
    attach_frozen_caches(_clip_policy(clip_dir), sampler, log=lambda _: None)
    clone = pickle.loads(pickle.dumps(sampler))
    a, b = sampler.batch(4), clone.batch(4)
    assert np.array_equal(a["vis"][K.GOAL_EMBEDDING], b["vis"][K.GOAL_EMBEDDING])
    assert len(clone.dataset) == len(sampler.dataset)


@pytest.mark.slow
def test_platform_train_builds_the_goal_cache_once_and_trains_from_it(clip_dir, tmp_path_factory, capsys) -> None:  # noqa: F811
    from platform.benchmarks import finalize
    from platform.config import load_config
    from platform.train import train

    root = tmp_path_factory.mktemp("calvin_train")
    write_official_calvin_split(root, image_size=32, gripper_size=24, tactile_size=(8, 6), validation=False)
    sets = ["data.benchmark=calvin", f"data.calvin.path={root}", "model.image_size_static=32",
            "model.image_size_gripper=24", "model.aug_shift_static=2", "model.aug_shift_gripper=2",
            "model.encoder.goal_encoder=clip", f"model.encoder.clip_vision_path={clip_dir}",
            "model.encoder.goal_dim=32", "model.mgf.image_size=32", "model.mgf.patch_size=8",
            "train.max_steps=2", "train.batch_vis=4", "train.batch_lang=2", "train.checkpoint_every=2",
            "train.log_every=1", "train.warmup_steps=1"]
    cfg = finalize(load_config(None, sets))
    train(cfg, tmp_path_factory.mktemp("run"))
    assert "frozen-encoder outputs read from caches: goal" in capsys.readouterr().out
    caches = list((root / ".cache_training_frozen").glob("rgb_static-*/embedding.npy"))
    assert len(caches) == 1
