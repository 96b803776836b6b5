"""The CALVIN reader on multi-scene splits (ABC, ABCD): scene_info.npy, the per-scene block order
of scenes A and C, the validation split, and the extra language-embedding folders."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from platform.config.calvin import CalvinDataConfig
from platform.data import keys as K
from platform.data.calvin import CalvinDataset
from tests.fixtures.calvin_official import (
    decode_frame_id,
    frame_vectors,
    write_official_calvin_split,
)

SMALL = dict(image_size=16, gripper_size=8, tactile_size=(4, 3))
SEG = 70  # frames per scene (one segment each, back to back; >= 64 for a language window)
# the scene YAMLs' object order (docs/calvin.md, "Block-slot order of scenes A and C"): which colour each stored slot holds
STORED_ORDER = {"calvin_scene_A": ("pink", "blue", "red"), "calvin_scene_B": ("red", "blue", "pink"),
                "calvin_scene_C": ("blue", "red", "pink"), "calvin_scene_D": ("red", "blue", "pink")}
SPLITS = {"ABC": ("calvin_scene_B", "calvin_scene_C", "calvin_scene_A"),
          "ABCD": ("calvin_scene_D", "calvin_scene_B", "calvin_scene_C", "calvin_scene_A")}
FIRST = 1000


def true_block(fid: int, color: str) -> np.ndarray:
    """The (6,) pose a frame gives one block: distinct per colour and frame."""
    return np.float64(fid) / 1000 + {"red": 10.0, "blue": 20.0, "pink": 30.0}[color] + np.arange(6) / 10


def write_multiscene_split(root: Path, scenes: tuple[str, ...]) -> dict:
    """An official-layout split whose scene_obs store blocks in each scene's own slot order."""
    out = write_official_calvin_split(root, first_frame=FIRST, segment_lengths=[SEG] * len(scenes),
                                      gap=0, n_lang=4, val_first_frame=FIRST - 200,
                                      **SMALL)
    info = {}
    for k, scene in enumerate(scenes):
        lo = FIRST + k * SEG
        info[scene] = [lo, lo + SEG - 1]
        for fid in range(lo, lo + SEG):
            path = root / "training" / f"episode_{fid:07d}.npz"
            with np.load(path) as f:
                data = {key: f[key] for key in f.files}
            so = data["scene_obs"].copy()
            for slot, color in enumerate(STORED_ORDER[scene]):
                so[6 + 6 * slot: 12 + 6 * slot] = true_block(fid, color)
            data["scene_obs"] = so
            np.savez(path, **data)
    if "calvin_scene_D" in scenes:  # official: training's scene_info also covers validation ids
        val_ids = out["validation"]["frame_ids"]
        assert val_ids[-1] < FIRST
        info["calvin_scene_D"] = [int(val_ids[0]), info["calvin_scene_D"][1]]
    np.save(root / "training" / "scene_info.npy", info, allow_pickle=True)
    return out


@pytest.fixture(scope="module", params=sorted(SPLITS))
def multiscene(request, tmp_path_factory) -> tuple[str, dict]:
    name = request.param
    return name, write_multiscene_split(tmp_path_factory.mktemp(name), SPLITS[name])


def test_scene_info_assigns_every_frame_to_its_scene(multiscene):
    name, split = multiscene
    ds = CalvinDataset(CalvinDataConfig(path=str(split["root"]), use_cache=False))
    assert ds.scenes() == {s: SEG for s in SPLITS[name]}
    for k, scene in enumerate(SPLITS[name]):
        assert ds.scene_of(FIRST + k * SEG) == scene == ds.scene_of(FIRST + (k + 1) * SEG - 1)


@pytest.mark.parametrize("use_cache", [False, True])
def test_scene_obs_blocks_are_red_blue_pink_in_every_scene_value_by_value(multiscene, use_cache):
    name, split = multiscene
    ds = CalvinDataset(CalvinDataConfig(path=str(split["root"]), use_cache=use_cache))
    ids = ds.frame_ids
    fixed = ds.scene_obs(ids)
    raw = ds.scene_obs(ids, canonical_block_order=False)
    assert fixed.shape == (len(ids), 24) and fixed.dtype == np.float32
    for row, fid in enumerate(ids):
        fid = int(fid)
        with np.load(split["training"]["dir"] / f"episode_{fid:07d}.npz") as f:
            stored = f["scene_obs"]
        np.testing.assert_array_equal(raw[row], stored.astype(np.float32))
        np.testing.assert_array_equal(fixed[row, :6], stored[:6].astype(np.float32))
        for slot, color in enumerate(("red", "blue", "pink")):
            np.testing.assert_array_equal(fixed[row, 6 + 6 * slot: 12 + 6 * slot],
                                          true_block(fid, color).astype(np.float32), err_msg=f"{fid} {color}")
    # batches of any shape keep their shape
    np.testing.assert_array_equal(ds.scene_obs(ids[:6].reshape(2, 3)), fixed[:6].reshape(2, 3, 24))


def test_samples_are_read_value_by_value_across_scene_boundaries(multiscene):
    name, split = multiscene
    ds = CalvinDataset(CalvinDataConfig(path=str(split["root"])))
    T = ds.cfg.action_chunk
    for k in range(len(SPLITS[name])):
        for t in (FIRST + k * SEG, FIRST + (k + 1) * SEG - T):
            s = ds.sample(t, np.random.default_rng(t))
            assert decode_frame_id(s[K.RGB_STATIC]) == t == decode_frame_id(s[K.RGB_GRIPPER])
            want = np.stack([frame_vectors(t + j)["rel_actions"] for j in range(T)]).astype(np.float32)
            np.testing.assert_array_equal(s[K.ACTIONS], want)
            np.testing.assert_array_equal(s[K.ROBOT_OBS], frame_vectors(t)["robot_obs"].astype(np.float32))
            # a window never reaches into the next scene's segment
            assert decode_frame_id(s[K.GOAL_RGB_STATIC]) <= FIRST + (k + 1) * SEG - 1


def test_validation_uses_training_scene_info(multiscene):
    name, split = multiscene
    val = CalvinDataset(CalvinDataConfig(path=str(split["root"]), split="validation", use_cache=False))
    first = int(val.frame_ids[0])
    # ABCD's scene_info covers validation (env D) ids; ABC's has no env D at all
    assert val.scene_of(first) == ("calvin_scene_D" if name == "ABCD" else None)
    assert val.scene_obs(val.frame_ids[:3]).shape == (3, 24)


def _write_lang_folder(split_dir: Path, folder: str, dim: int, seed: int) -> np.ndarray:
    """A sibling of lang_annotations with the same windows and `dim`-d embeddings."""
    ann = np.load(split_dir / "lang_annotations" / "auto_lang_ann.npy", allow_pickle=True).item()
    emb = np.random.default_rng(seed).standard_normal((len(ann["language"]["ann"]), 1, dim))
    ann["language"]["emb"] = emb.astype(np.float32)
    (split_dir / folder).mkdir(exist_ok=True)
    np.save(split_dir / folder / "auto_lang_ann.npy", ann, allow_pickle=True)
    return ann["language"]["emb"]


def test_extra_language_embedding_folders_are_read_like_lang_annotations(multiscene, tmp_path):
    _, split = multiscene
    tr = split["training"]["dir"]
    emb = _write_lang_folder(tr, "lang_clip_ViTB32", 512, 0)
    mini = _write_lang_folder(tr, "lang_paraphrase-MiniLM-L3-v2", 384, 1)
    base = CalvinDataset(CalvinDataConfig(path=str(split["root"]), use_cache=False))
    clip = CalvinDataset(CalvinDataConfig(path=str(split["root"]), use_cache=False,
                                          lang_folder="lang_clip_ViTB32"))
    other = CalvinDataset(CalvinDataConfig(path=str(split["root"]), use_cache=False,
                                           lang_folder="lang_paraphrase-MiniLM-L3-v2"))
    assert clip.lang_text == base.lang_text and np.array_equal(clip.lang_start, base.lang_start)
    np.testing.assert_array_equal(clip.lang_embeddings(), emb[clip._lang_rows])
    assert clip.lang_embeddings().shape[1:] == (1, 512) and other.lang_embeddings().shape[1:] == (1, 384)
    np.testing.assert_array_equal(other.lang_embeddings(), mini[other._lang_rows])
    with pytest.raises(FileNotFoundError, match=r"lang_clip_resnet50.*lang_clip_ViTB32"):
        CalvinDataset(CalvinDataConfig(path=str(split["root"]), use_cache=False,
                                       lang_folder="lang_clip_resnet50"))


def test_validation_rollout_embeddings_give_one_sentence_per_task(multiscene):
    _, split = multiscene
    val = CalvinDataset(CalvinDataConfig(path=str(split["root"]), split="validation", use_cache=False))
    emb = val.val_embeddings()
    assert emb["open_drawer"]["ann"][0] == "pull the handle to open the drawer"
    assert emb["open_drawer"]["emb"].shape == (1, 1, 384)
