"""The LIBERO HDF5 reader: official layout, the sparse (2 %) label split and action-free mode."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

h5py = pytest.importorskip("h5py")

from platform.config.libero import LiberoDataConfig  # noqa: E402
from platform.data import keys as K  # noqa: E402
from platform.data.batching import PlayBatchSampler  # noqa: E402
from platform.data.libero import (  # noqa: E402
    LiberoDataset,
    LiberoFormatError,
    language_from_bddl,
    sparse_label_split,
)

BDDL = """(define (problem LIBERO_Tabletop_Manipulation)
  (:domain robosuite)
  (:language Pick up the {text} and place it in the basket)
  (:objects {obj}_1 - {obj} basket_1 - basket)
)"""


def write_official_file(path: Path, obj: str, n_demos: int, lengths=None, size: int = 16,
                        with_actions: bool = True, lang_in_problem_info: bool = True) -> None:
    """One task file in the official LIBERO layout; frame k of demo d encodes (d, k) in pixels."""
    rng = np.random.default_rng(len(obj))
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        info = {"problem_name": "libero_tabletop_manipulation", "domain_name": "robosuite"}
        if lang_in_problem_info:
            info["language_instruction"] = f"pick up the {obj.replace('_', ' ')} and place it in the basket"
        data.attrs["problem_info"] = json.dumps(info)
        data.attrs["env_args"] = json.dumps({"type": 1, "env_kwargs": {}})
        data.attrs["bddl_file_content"] = BDDL.format(obj=obj, text=obj.replace("_", " "))
        for d in range(n_demos):
            n = lengths[d] if lengths else 20 + d
            g = data.create_group(f"demo_{d}")
            obs = g.create_group("obs")
            img = np.zeros((n, size, size, 3), dtype=np.uint8)
            img[:, :, :, 0] = np.arange(n, dtype=np.uint8)[:, None, None]  # frame index
            img[:, :, :, 1] = d
            img[:, 0, :, 2] = 255  # top row of the stored (upside-down) image
            obs.create_dataset("agentview_rgb", data=img)
            obs.create_dataset("eye_in_hand_rgb", data=img[:, :8, :8])
            obs.create_dataset("ee_pos", data=rng.normal(size=(n, 3)))
            obs.create_dataset("ee_ori", data=rng.normal(size=(n, 3)))
            obs.create_dataset("gripper_states", data=rng.normal(size=(n, 2)))
            obs.create_dataset("joint_states", data=rng.normal(size=(n, 7)))
            if with_actions:
                act = np.tile(np.arange(n, dtype=np.float64)[:, None] / 100, (1, 7))
                act[:, 6] = 1.0  # LIBERO: +1 = close
                g.create_dataset("actions", data=act)


@pytest.fixture
def libero_dir(tmp_path: Path) -> Path:
    """Two task files, 50 demos each (the paper's per-task count), 16 px images."""
    root = tmp_path / "libero_object"
    root.mkdir()
    write_official_file(root / "soup_demo.hdf5", "alphabet_soup", 50, lengths=[12] * 50)
    write_official_file(root / "cheese_demo.hdf5", "cream_cheese", 50, lengths=[14] * 50,
                        lang_in_problem_info=False)
    return root


def test_reader_reads_official_layout_and_conventions(libero_dir: Path) -> None:
    ds = LiberoDataset(LiberoDataConfig(path=str(libero_dir), action_chunk=4, foresight=3))
    assert len(ds.task_lang) == 2 and len(ds.demo_len) == 100
    assert ds.num_frames == 50 * 12 + 50 * 14
    assert ds.len_vis == 50 * (12 - 3) + 50 * (14 - 3)
    # the instruction of the second file comes from its BDDL problem
    assert sorted(ds.task_lang) == ["pick up the alphabet soup and place it in the basket",
                                    "pick up the cream cheese and place it in the basket"]
    rng = np.random.default_rng(0)
    cheese = ds.task_lang.index("pick up the cream cheese and place it in the basket")
    demo = int(np.flatnonzero(ds.demo_task == cheese)[5])
    t = int(ds.demo_start[demo]) + 2
    s = ds.sample(t, rng)
    assert s[K.RGB_STATIC].shape == (16, 16, 3) and s[K.RGB_GRIPPER].shape == (8, 8, 3)
    assert s[K.RGB_STATIC][0, 0, 0] == 2 and s[K.RGB_STATIC][0, 0, 1] == 5  # frame 2 of demo 5
    assert s[K.RGB_STATIC][-1, 0, 2] == 255 and s[K.RGB_STATIC][0, 0, 2] == 0  # flipped upright
    assert s[K.FUTURE_RGB_STATIC][0, 0, 0] == 5  # t + v
    assert s[K.GOAL_RGB_STATIC][0, 0, 0] == 13  # the demo's final frame (paper)
    np.testing.assert_allclose(s[K.ACTIONS][:, 0], np.arange(2, 6) / 100, rtol=1e-6)
    assert np.all(s[K.ACTIONS][:, 6] == -1.0)  # LIBERO +1 close -> platform -1 close
    assert s[K.ROBOT_OBS].shape == (15,) and s[K.ROBOT_OBS].dtype == np.float32
    stats = ds.statistics()
    assert len(stats["robot_obs"]["mean"]) == 15 and len(stats["act_min_bound"]) == 7


def test_dataset_pickles_without_copying_the_memory_maps(libero_dir: Path) -> None:
    import pickle

    ds = LiberoDataset(LiberoDataConfig(path=str(libero_dir), action_chunk=4))
    blob = pickle.dumps(ds)
    assert len(blob) < ds._arrays["rgb_static"].nbytes  # the frames are not in the pickle
    back = pickle.loads(blob)
    rng = np.random.default_rng(0)
    np.testing.assert_array_equal(back.sample(7, rng)[K.RGB_STATIC], ds.sample(7, rng)[K.RGB_STATIC])


def test_windows_never_cross_demo_boundaries(libero_dir: Path) -> None:
    ds = LiberoDataset(LiberoDataConfig(path=str(libero_dir), action_chunk=4, use_cache=False))
    starts = ds.vis_start(np.arange(ds.len_vis))
    demo = ds.demo_of(starts)
    assert np.all(starts + 3 <= ds.demo_end[demo])
    assert len(np.unique(starts)) == ds.len_vis
    last = ds.demo_end[0] - 2  # only 3 actions left in demo 0
    with pytest.raises(ValueError, match="leave their demo"):
        ds.sample_batch(np.array([last]), np.random.default_rng(0))


def test_two_percent_split_labels_one_demo_per_task(libero_dir: Path) -> None:
    ds = LiberoDataset(LiberoDataConfig(path=str(libero_dir), action_chunk=4))
    for task in range(2):
        assert ds.demo_labelled[ds.demo_task == task].sum() == 1  # 1 of 50 = 2 %
    assert ds.len_lang == 2
    sampler = PlayBatchSampler(ds, batch_vis=6, batch_lang=5, seed=0)
    batch = sampler.batch(3)
    lang = batch["lang"]
    assert lang[K.HAS_LANG].all() and not batch["vis"][K.HAS_LANG].any()
    assert set(lang[K.LANG_TEXT]) <= set(ds.task_lang)
    # every labelled window comes from a labelled demo, and carries that demo's task text
    demo = ds.demo_of(lang[K.FRAME_ID])
    assert ds.demo_labelled[demo].all()
    assert [ds.task_lang[ds.demo_task[d]] for d in demo] == lang[K.LANG_TEXT]
    # the step-indexed batch is reproducible
    again = sampler.batch(3)
    np.testing.assert_array_equal(again["lang"][K.FRAME_ID], lang[K.FRAME_ID])


def test_label_fraction_is_a_config_value() -> None:
    task = "pick_up_the_ketchup_and_place_it_in_the_basket"
    assert sparse_label_split(50, 0.02, 0, task).sum() == 1
    assert sparse_label_split(50, 0.10, 0, task).sum() == 5  # the pretraining study
    assert sparse_label_split(5, 0.10, 0, task).sum() == 1  # at least one when fraction > 0
    assert sparse_label_split(50, 0.0, 0, task).sum() == 0
    assert sparse_label_split(50, 1.0, 0, task).all()
    a, b = sparse_label_split(50, 0.1, 0, task), sparse_label_split(50, 0.1, 1, task)
    assert not np.array_equal(a, b)  # the split seed picks different demos
    np.testing.assert_array_equal(a, sparse_label_split(50, 0.1, 0, task))
    assert not np.array_equal(a, sparse_label_split(50, 0.1, 0, "another_task"))  # keyed by name


def test_num_demos_keeps_the_first_demos(libero_dir: Path) -> None:
    ds = LiberoDataset(LiberoDataConfig(path=str(libero_dir), num_demos=5, lang_fraction=0.1,
                                        action_chunk=4))
    assert len(ds.demo_len) == 10
    assert [n.split(":")[1] for n in ds.demo_name[:5]] == [f"demo_{i}" for i in range(5)]
    assert ds.len_lang == 2


def test_action_free_mode_reads_files_without_actions(tmp_path: Path) -> None:
    write_official_file(tmp_path / "video.hdf5", "milk", 4, with_actions=False)
    with pytest.raises(LiberoFormatError, match="demo_0/actions"):
        LiberoDataset(LiberoDataConfig(path=str(tmp_path), action_chunk=4, use_cache=False))
    ds = LiberoDataset(LiberoDataConfig(path=str(tmp_path), action_chunk=4, action_free=True,
                                        lang_fraction=0.25))
    batch = PlayBatchSampler(ds, 3, 2, seed=1).batch(0)
    assert batch["vis"][K.ACTIONS].shape == (3, 4, 7)
    assert not batch["vis"][K.ACTIONS].any()
    assert batch["lang"] is not None and batch["lang"][K.HAS_LANG].all()


def test_action_free_policy_trains_only_mgf_and_cla(libero_dir: Path, torch_one_thread) -> None:
    import dataclasses

    import torch

    from models.mdt.config import smoke_config
    from models.mdt.policy import MDTPolicy
    from platform.module import to_play_batch

    ds = LiberoDataset(LiberoDataConfig(path=str(libero_dir), action_chunk=10, action_free=True,
                                        lang_fraction=0.1))
    cfg = dataclasses.replace(smoke_config(), action_free=True, image_size_static=32,
                              image_size_gripper=32)
    cfg.mgf = dataclasses.replace(cfg.mgf, image_size=32)
    torch.manual_seed(0)
    policy = MDTPolicy(cfg)
    policy.set_normalization(ds.statistics())
    batch = to_play_batch(PlayBatchSampler(ds, 4, 4, seed=0).batch(0))
    loss, logs = policy.compute_loss(batch)
    assert "loss_sm" not in logs and "loss_mgf" in logs and "loss_cla" in logs
    loss.backward()
    # the action decoder gets no gradient; the encoder does (through MGF and CLA)
    dec = [p.grad for n, p in policy.named_parameters() if n.startswith("transformer.dec")]
    assert dec and all(g is None or not g.any() for g in dec)
    assert any(p.grad is not None and p.grad.any() for p in policy.static_encoder.parameters())


def test_bad_files_raise_errors_naming_file_and_key(tmp_path: Path) -> None:
    bad = tmp_path / "bad.hdf5"
    with h5py.File(bad, "w") as f:
        f.create_group("data").create_group("demo_0").create_group("obs")
        f["data"].attrs["problem_info"] = json.dumps({"language_instruction": "x"})
    with pytest.raises(LiberoFormatError, match=r"bad\.hdf5.*agentview_rgb"):
        LiberoDataset(LiberoDataConfig(path=str(bad), use_cache=False))
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="no LIBERO files"):
        LiberoDataset(LiberoDataConfig(path=str(tmp_path / "empty")))
    with pytest.raises(ValueError, match="lang_fraction"):
        LiberoDataConfig(lang_fraction=1.5)
    assert language_from_bddl(BDDL.format(obj="milk", text="Milk")) == "pick up the milk and place it in the basket"


@pytest.mark.slow
def test_platform_train_on_libero_action_free_then_init_from(libero_dir: Path, tmp_path: Path,
                                                              torch_one_thread) -> None:
    """The pretraining hand-over: an action-free run, then a normal run initialised from it."""
    import torch

    from models.registry import build_policy
    from platform.benchmarks import finalize
    from platform.config import load_config
    from platform.train import init_weights_from, train

    common = [
        "data.benchmark=libero", f"data.libero.path={libero_dir}", "data.libero.lang_fraction=0.1",
        "data.libero.suite=libero_object", "train.max_steps=2", "train.batch_vis=4",
        "train.batch_lang=2", "train.warmup_steps=0", "train.log_every=1",
        "model.image_size_static=32", "model.image_size_gripper=32", "model.mgf.image_size=32",
        f"output_dir={tmp_path / 'runs'}",
    ]
    pre = finalize(load_config(None, common + ["data.libero.action_free=true", "name=pre"]))
    assert pre.model.action_free  # data.libero.action_free reaches the model
    ckpt = train(pre, tmp_path / "pre")
    assert (ckpt / "policy.pt").is_file()

    fine = finalize(load_config(None, common + [f"train.init_from={tmp_path / 'pre'}", "name=ft"]))
    assert not fine.model.action_free
    policy = build_policy(fine.policy, fine.model)
    init_weights_from(policy, str(tmp_path / "pre"))
    saved = torch.load(ckpt / "policy.pt", weights_only=True)["ema"]
    for k, v in policy.state_dict().items():
        torch.testing.assert_close(v, saved[k])
    final = train(fine, tmp_path / "ft")
    assert (final / "policy.pt").is_file()

    other = finalize(load_config(None, common + ["model.transformer.dim=64"]))
    with pytest.raises(ValueError, match="do not fit this policy"):
        init_weights_from(build_policy(other.policy, other.model), str(tmp_path / "pre"))
