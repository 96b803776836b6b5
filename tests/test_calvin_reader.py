"""Specification of the CALVIN reader against a hand-written split in the official layout."""

from __future__ import annotations

import json
import pickle
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from platform.config.calvin import CalvinDataConfig
from platform.data import cache as cache_mod
from platform.data import keys as K
from platform.data.batching import PlayBatchSampler
from platform.data.cache import CalvinFormatError
from platform.data.calvin import CalvinDataset, parse_statistics
from platform.data.goal_sampling import (
    goal_offsets,
    sample_goal_offset,
    sample_goal_offsets,
    truncated_geometric_mean,
)
from tests.fixtures.calvin_official import decode_frame_id, write_official_calvin_split

T, V = 10, 3
SMALL = dict(image_size=24, gripper_size=12, tactile_size=(8, 6))


@pytest.fixture(scope="module")
def split(tmp_path_factory) -> dict:
    return write_official_calvin_split(tmp_path_factory.mktemp("calvin"), **SMALL)


@pytest.fixture(scope="module")
def ds(split) -> CalvinDataset:
    return CalvinDataset(CalvinDataConfig(path=str(split["root"])))


@pytest.fixture(scope="module")
def raw_ds(split) -> CalvinDataset:
    return CalvinDataset(CalvinDataConfig(path=str(split["root"]), use_cache=False))


def npz(split, fid: int) -> dict:
    with np.load(split["training"]["dir"] / f"episode_{fid:07d}.npz") as f:
        return {k: f[k] for k in f.files}


def seg_end_of(split, fid: int) -> int:
    return next(e for s, e in split["training"]["segments"] if s <= fid <= e)


def all_vis_starts(ds) -> np.ndarray:
    return ds.vis_start(np.arange(ds.len_vis))


def copy_split(split, tmp_path) -> Path:
    dst = tmp_path / "copy"
    shutil.copytree(split["root"], dst, ignore=shutil.ignore_patterns(".cache_*"))
    return dst


# ---- loading ---------------------------------------------------------------------------------
def test_reader_loads_official_layout_with_nonzero_first_frame_and_gaps(split, ds):
    segs = split["training"]["segments"]
    assert segs[0][0] == 358482 and segs[1][0] > segs[0][1] + 1  # offset ids, gap
    assert ds.segments.tolist() == [list(s) for s in segs]
    assert ds.len_vis == sum(e - s + 1 - T + 1 for s, e in segs)
    assert ds.len_lang == len(split["training"]["annotations"])
    assert ds.lang_text == [a[2] for a in split["training"]["annotations"]]
    assert ds.scene_of(358482) == "calvin_scene_D"
    assert np.array_equal(ds.frame_ids, split["training"]["frame_ids"])


def test_validation_split_reads_scene_info_from_its_training_sibling(split):
    val = CalvinDataset(
        CalvinDataConfig(path=str(split["root"]), split="validation", use_cache=False)
    )
    assert not (split["root"] / "validation" / "scene_info.npy").exists()
    assert val.scene_info == {"calvin_scene_D": (358482, int(split["training"]["frame_ids"][-1]))}
    assert val.frame_ids[0] == 553567 and val.scene_of(553567) is None  # not in the fixture's range
    assert (split["root"] / "validation" / "lang_annotations" / "embeddings.npy").is_file()


def test_file_naming_pattern_is_detected_not_assumed(split, tmp_path):
    root = copy_split(split, tmp_path)
    for f in (root / "training").glob("episode_*.npz"):
        f.rename(f.with_name(f"frame_{int(f.stem.split('_')[1]):09d}.npz"))
    d = CalvinDataset(CalvinDataConfig(path=str(root), use_cache=False))
    assert d.frame_path(358482).name == "frame_000358482.npz"
    assert decode_frame_id(d.sample(358482, np.random.default_rng(0))[K.RGB_STATIC]) == 358482


# ---- sample contents -------------------------------------------------------------------------
def test_sample_has_exactly_the_contract_keys_and_dtypes(ds):
    s = ds.sample(358482, np.random.default_rng(0))
    assert set(s) == set(K.ALL)
    for key in (
        K.RGB_STATIC,
        K.RGB_GRIPPER,
        K.GOAL_RGB_STATIC,
        K.FUTURE_RGB_STATIC,
        K.FUTURE_RGB_GRIPPER,
    ):
        assert s[key].dtype == np.uint8 and s[key].ndim == 3 and s[key].shape[-1] == 3
    assert s[K.ACTIONS].shape == (T, 7) and s[K.ACTIONS].dtype == np.float32
    assert s[K.ROBOT_OBS].shape == (15,) and s[K.ROBOT_OBS].dtype == np.float32
    assert isinstance(s[K.FRAME_ID], int) and isinstance(s[K.HAS_LANG], bool)


def test_current_images_identify_the_window_start_frame(split, ds):
    for t in (
        358482,
        358500,
        split["training"]["segments"][1][0],
        split["training"]["segments"][2][1] - T + 1,
    ):
        s = ds.sample(t, np.random.default_rng(t))
        assert decode_frame_id(s[K.RGB_STATIC]) == t
        assert decode_frame_id(s[K.RGB_GRIPPER]) == t
        assert s[K.FRAME_ID] == t


def test_action_chunk_equals_rel_actions_t_to_t_plus_T_as_float32(split, ds):
    t = split["training"]["segments"][1][0] + 5
    s = ds.sample(t, np.random.default_rng(0))
    expected = np.stack([npz(split, t + k)["rel_actions"] for k in range(T)]).astype(np.float32)
    assert npz(split, t)["rel_actions"].dtype == np.float64  # as real dumps read
    np.testing.assert_array_equal(s[K.ACTIONS], expected)
    np.testing.assert_array_equal(s[K.ROBOT_OBS], npz(split, t)["robot_obs"].astype(np.float32))


def test_future_frame_is_t_plus_foresight_clipped_to_segment_end(split, ds):
    seg_end = split["training"]["segments"][0][1]
    for t in (358490, seg_end - T + 1):
        s = ds.sample(t, np.random.default_rng(0))
        want = min(t + V, seg_end)
        assert decode_frame_id(s[K.FUTURE_RGB_STATIC]) == want
        assert decode_frame_id(s[K.FUTURE_RGB_GRIPPER]) == want
    assert (
        decode_frame_id(ds.sample(358490, np.random.default_rng(0))[K.FUTURE_RGB_STATIC]) == 358493
    )


def test_goal_offset_in_20_to_50_frames_unless_clipped_by_segment_end(split, ds):
    rng = np.random.default_rng(1)
    starts = all_vis_starts(ds)
    clipped = 0
    for t in rng.choice(starts, size=300):
        t = int(t)
        goal = decode_frame_id(ds.sample(t, rng)[K.GOAL_RGB_STATIC])
        end = seg_end_of(split, t)
        if goal == end and end - t < 50:
            clipped += 1
            assert end - t <= 50
        else:
            assert 20 <= goal - t <= 50
        assert goal <= end
    assert 0 < clipped < 300


def test_authors_goal_mode_puts_goal_31_to_60_frames_after_the_observation(split):
    d = CalvinDataset(CalvinDataConfig(path=str(split["root"]), goal_offset_mode="authors"))
    t = split["training"]["segments"][1][0]  # a 130-frame segment: no clipping from here
    rng = np.random.default_rng(0)
    offs = [decode_frame_id(d.sample(t, rng)[K.GOAL_RGB_STATIC]) - t for _ in range(200)]
    assert min(offs) >= 31 and max(offs) <= 60
    assert min(offs) <= 33  # geometric: mass piles up at the low end


def test_windows_never_cross_a_segment_gap(split, ds):
    starts = all_vis_starts(ds)
    seg_of = {
        int(f): i for i, (s, e) in enumerate(split["training"]["segments"]) for f in range(s, e + 1)
    }
    assert all(
        int(t) in seg_of and int(t) + T - 1 in seg_of and seg_of[int(t)] == seg_of[int(t) + T - 1]
        for t in starts
    )
    b = PlayBatchSampler(ds, 64, 16, seed=3).batch(0)
    for part in (b["vis"], b["lang"]):
        for i, t in enumerate(part[K.FRAME_ID]):
            for key in (K.GOAL_RGB_STATIC, K.FUTURE_RGB_STATIC):
                assert seg_of[decode_frame_id(part[key][i])] == seg_of[int(t)]
    with pytest.raises(ValueError, match="leave the segment"):
        ds.sample(split["training"]["segments"][0][1] - T + 2, np.random.default_rng(0))
    with pytest.raises(KeyError, match="outside every segment"):
        ds.sample(split["training"]["segments"][0][1] + 1, np.random.default_rng(0))  # in the gap


def test_lang_samples_carry_annotation_text_and_has_lang(split, ds):
    for i, (a_start, a_end, text, _task) in enumerate(split["training"]["annotations"]):
        for t in (a_start, a_end - T + 1):
            s = ds.sample(t, np.random.default_rng(i), lang_index=i)
            assert s[K.LANG_TEXT] == text and s[K.HAS_LANG] is True
            assert decode_frame_id(s[K.RGB_STATIC]) == t
    a_start, a_end = split["training"]["annotations"][0][:2]
    with pytest.raises(ValueError, match="start range"):
        ds.sample(a_end - T + 2, np.random.default_rng(0), lang_index=0)


def test_lang_goal_may_extend_past_the_annotation_to_the_segment_end(split, ds):
    a_start, a_end = split["training"]["annotations"][0][:2]
    rng = np.random.default_rng(0)
    goals = [
        decode_frame_id(ds.sample(a_end - T + 1, rng, lang_index=0)[K.GOAL_RGB_STATIC])
        for _ in range(50)
    ]
    assert max(goals) > a_end and max(goals) <= seg_end_of(split, a_start)


def test_unlabelled_samples_have_empty_text_and_no_lang(ds):
    s = ds.sample(358482, np.random.default_rng(0))
    assert s[K.LANG_TEXT] == "" and s[K.HAS_LANG] is False
    vis = PlayBatchSampler(ds, 8, 0, seed=0).batch(0)["vis"]
    assert vis[K.LANG_TEXT] == [""] * 8 and not vis[K.HAS_LANG].any()


def test_scene_obs_block_slots_are_reordered_to_red_blue_pink_for_scene_a(split, tmp_path):
    root = copy_split(split, tmp_path)
    np.save(
        root / "training" / "scene_info.npy",
        {"calvin_scene_A": [358482, 358900]},
        allow_pickle=True,
    )
    d = CalvinDataset(CalvinDataConfig(path=str(root), use_cache=False))
    raw = d.scene_obs(np.array([358482]), canonical_block_order=False)[0]
    fixed = d.scene_obs(np.array([358482]))[0]
    assert raw.dtype == np.float32 and raw.shape == (24,)
    np.testing.assert_array_equal(fixed[:6], raw[:6])
    np.testing.assert_array_equal(fixed[6:12], raw[18:24])  # A stores pink, blue, red
    np.testing.assert_array_equal(fixed[12:18], raw[12:18])
    np.testing.assert_array_equal(fixed[18:24], raw[6:12])


# ---- cache -----------------------------------------------------------------------------------
def test_cached_and_uncached_paths_return_identical_samples(ds, raw_ds):
    for t in all_vis_starts(ds)[::37]:
        a, b = (
            ds.sample(int(t), np.random.default_rng(int(t))),
            raw_ds.sample(int(t), np.random.default_rng(int(t))),
        )
        for key in K.ALL:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    ba, bb = PlayBatchSampler(ds, 16, 8, 7).batch(11), PlayBatchSampler(raw_ds, 16, 8, 7).batch(11)
    for part in ("vis", "lang"):
        for key in K.ALL:
            np.testing.assert_array_equal(
                np.asarray(ba[part][key]), np.asarray(bb[part][key]), err_msg=key
            )


def test_valid_cache_is_reused_without_rebuilding(split, tmp_path, monkeypatch):
    cfg = CalvinDataConfig(path=str(split["root"]), cache_dir=str(tmp_path / "c"))
    CalvinDataset(cfg)
    monkeypatch.setattr(cache_mod, "_build", lambda *a, **k: pytest.fail("rebuilt a valid cache"))
    CalvinDataset(cfg).sample(358482, np.random.default_rng(0))


def test_crashed_cache_build_leaves_nothing_that_is_used(split, tmp_path, monkeypatch):
    cache_dir = tmp_path / "c"
    real_load, calls = cache_mod.load_frame, {"n": 0}

    def crash_midway(path, keys):
        calls["n"] += 1
        if calls["n"] > 100:
            raise OSError("disk full")
        return real_load(path, keys)

    monkeypatch.setattr(cache_mod, "load_frame", crash_midway)
    with pytest.raises(OSError, match="disk full"):
        CalvinDataset(CalvinDataConfig(path=str(split["root"]), cache_dir=str(cache_dir)))
    assert not cache_dir.exists()
    assert [p.name for p in tmp_path.iterdir()] == [".c.lock"]  # temp dir cleaned up
    monkeypatch.setattr(cache_mod, "load_frame", real_load)
    d = CalvinDataset(CalvinDataConfig(path=str(split["root"]), cache_dir=str(cache_dir)))
    t = split["training"]["segments"][1][1] - T + 1
    assert decode_frame_id(d.sample(t, np.random.default_rng(0))[K.RGB_STATIC]) == t


def _cache_bytes(cache_dir: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(cache_dir.iterdir())}


def test_a_conversion_split_over_processes_writes_the_same_cache_and_names_a_bad_frame(
        split, ds, tmp_path, monkeypatch, capsys):
    # 290 frames in chunks of 256 over 3 spawned processes (a conversion of >= 2,000 frames per
    # process on this many cores does that by itself), against the module's one-process build
    monkeypatch.setattr(cache_mod, "FRAMES_PER_PROCESS", 1)
    monkeypatch.setattr(cache_mod.os, "sched_getaffinity", lambda pid: {0, 1, 2}, raising=False)
    many = CalvinDataset(CalvinDataConfig(path=str(split["root"]), cache_dir=str(tmp_path / "many"),
                                          cache_workers=3))
    assert "with 3 processes" in capsys.readouterr().err
    assert _cache_bytes(tmp_path / "many") == _cache_bytes(ds._cache.cache_dir)  # byte for byte
    t = split["training"]["segments"][2][0]
    assert decode_frame_id(many.sample(t, np.random.default_rng(0))[K.RGB_STATIC]) == t

    root = copy_split(split, tmp_path)
    bad = root / "training" / f"episode_{split['training']['segments'][2][1] - 3:07d}.npz"  # last chunk
    bad.write_bytes(bad.read_bytes()[:200])  # a truncated copy
    with pytest.raises(CalvinFormatError, match=re.escape(str(bad)) + ".*not a readable npz"):
        CalvinDataset(CalvinDataConfig(path=str(root), cache_dir=str(tmp_path / "c"), cache_workers=3))
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".c")) == [".c.lock"]


def test_temp_dir_of_a_killed_build_is_ignored_and_removed(split, tmp_path):
    stale = tmp_path / ".c.tmp-999999999-deadbeef"  # a build whose process died mid-way
    stale.mkdir()
    (stale / "rgb_static.npy").write_bytes(b"partial")
    d = CalvinDataset(CalvinDataConfig(path=str(split["root"]), cache_dir=str(tmp_path / "c")))
    assert not stale.exists() and (tmp_path / "c" / "fingerprint.json").is_file()
    assert decode_frame_id(d.sample(358482, np.random.default_rng(0))[K.RGB_STATIC]) == 358482


@pytest.mark.parametrize("damage", ["no_fingerprint", "truncated_array", "other_split"])
def test_incomplete_or_foreign_cache_is_rebuilt_not_used(split, raw_ds, tmp_path, damage):
    cache_dir = tmp_path / "c"
    cfg = CalvinDataConfig(path=str(split["root"]), cache_dir=str(cache_dir))
    CalvinDataset(cfg)
    if damage == "no_fingerprint":
        (cache_dir / "fingerprint.json").unlink()
    elif damage == "truncated_array":
        f = cache_dir / "rgb_static.npy"
        f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    else:
        fp = json.loads((cache_dir / "fingerprint.json").read_text())
        fp["source"]["last_file"] = "episode_9999999.npz"
        (cache_dir / "fingerprint.json").write_text(json.dumps(fp))
    assert not cache_mod.is_valid_cache(cache_dir, _fingerprint(raw_ds))
    d = CalvinDataset(cfg)
    assert cache_mod.is_valid_cache(cache_dir, _fingerprint(raw_ds))
    t = split["training"]["segments"][2][0]
    np.testing.assert_array_equal(
        d.sample(t, np.random.default_rng(0))[K.RGB_STATIC],
        raw_ds.sample(t, np.random.default_rng(0))[K.RGB_STATIC],
    )


def _fingerprint(d: CalvinDataset) -> dict:
    return d.cache_fingerprint()


# ---- batches ---------------------------------------------------------------------------------
def test_batch_sampler_is_deterministic_per_seed_and_step(ds):
    a, b = PlayBatchSampler(ds, 32, 8, seed=5), PlayBatchSampler(ds, 32, 8, seed=5)
    for step in (0, 9, 10_000):
        x, y = a.batch(step), b.batch(step)
        for part in ("vis", "lang"):
            for key in K.ALL:
                np.testing.assert_array_equal(np.asarray(x[part][key]), np.asarray(y[part][key]))
    assert not np.array_equal(a.batch(1)["vis"][K.FRAME_ID], a.batch(2)["vis"][K.FRAME_ID])
    assert not np.array_equal(
        a.batch(1)["vis"][K.FRAME_ID],
        PlayBatchSampler(ds, 32, 8, seed=6).batch(1)["vis"][K.FRAME_ID],
    )


def test_batch_stacks_every_contract_key(ds):
    b = PlayBatchSampler(ds, 6, 4, seed=0).batch(3)
    # the contract's keys, and the goal frame's id (what frozen goal caches are looked up by)
    assert set(b["vis"]) == set(K.ALL) | {K.GOAL_FRAME_ID} == set(b["lang"])
    for part in ("vis", "lang"):
        assert [decode_frame_id(g) for g in b[part][K.GOAL_RGB_STATIC]] == b[part][K.GOAL_FRAME_ID].tolist()
    assert b["vis"][K.RGB_STATIC].shape == (6, 24, 24, 3) and b["vis"][K.ACTIONS].shape == (6, T, 7)
    assert b["lang"][K.HAS_LANG].all() and all(
        isinstance(x, str) and x for x in b["lang"][K.LANG_TEXT]
    )
    ann = {a[2]: a for a in ds_annotations(ds)}
    for t, text in zip(b["lang"][K.FRAME_ID], b["lang"][K.LANG_TEXT], strict=True):
        assert any(s <= t <= last for s, last, tx in ann.values() if tx == text)


def ds_annotations(ds):
    return [
        (int(s), int(last), text)
        for s, last, text in zip(ds.lang_start, ds.lang_last_start, ds.lang_text, strict=True)
    ]


def test_sampler_pickles_small_and_reopens_memmaps(ds):
    sampler = PlayBatchSampler(ds, 8, 4, seed=1)
    want = sampler.batch(4)
    blob = pickle.dumps(sampler)
    assert len(blob) < 200_000  # memmaps are not copied into the pickle
    got = pickle.loads(blob).batch(4)
    np.testing.assert_array_equal(got["vis"][K.RGB_STATIC], want["vis"][K.RGB_STATIC])


def test_no_annotations_gives_lang_none(split, tmp_path):
    root = copy_split(split, tmp_path)
    (root / "training" / "lang_annotations" / "auto_lang_ann.npy").unlink()
    d = CalvinDataset(CalvinDataConfig(path=str(root), use_cache=False, lang_required=False))
    assert d.len_lang == 0 and PlayBatchSampler(d, 4, 4, 0).batch(0)["lang"] is None


# ---- goal offsets ----------------------------------------------------------------------------
def test_goal_offset_distribution_is_bounded_truncated_geometric():
    rng = np.random.default_rng(0)
    draws = np.array([sample_goal_offset(rng) for _ in range(4000)])
    vec = sample_goal_offsets(rng, 20_000)
    want = truncated_geometric_mean(0.1, 20, 50)  # about 30.6
    for x, tol in ((draws, 0.6), (vec, 0.3)):
        assert x.min() >= 20 and x.max() <= 50
        assert abs(x.mean() - want) < tol
    # geometric shape: P(20) / P(21) = 1 / (1 - p)
    ratio = (vec == 20).mean() / (vec == 21).mean()
    assert abs(ratio - 1 / 0.9) < 0.15
    authors = goal_offsets(rng, 5000, mode="authors", action_chunk=10)
    assert authors.min() >= 31 and authors.max() <= 60


# ---- errors ----------------------------------------------------------------------------------
def test_missing_ep_start_end_ids_names_the_file(split, tmp_path):
    root = copy_split(split, tmp_path)
    (root / "training" / "ep_start_end_ids.npy").unlink()
    with pytest.raises(FileNotFoundError, match="ep_start_end_ids.npy"):
        CalvinDataset(CalvinDataConfig(path=str(root)))


@pytest.mark.parametrize("use_cache", [False, True])
def test_missing_npz_key_names_the_file_and_key(split, tmp_path, use_cache):
    root = copy_split(split, tmp_path)
    f = root / "training" / "episode_0358490.npz"
    data = dict(np.load(f))
    del data["rel_actions"]
    np.savez(f, **data)
    d_cfg = CalvinDataConfig(path=str(root), use_cache=use_cache)
    with pytest.raises(CalvinFormatError, match=r"episode_0358490\.npz.*'rel_actions'"):
        CalvinDataset(d_cfg).sample(358485, np.random.default_rng(0))


def test_missing_lang_or_statistics_file_names_the_file(split, tmp_path):
    root = copy_split(split, tmp_path)
    (root / "training" / "lang_annotations" / "auto_lang_ann.npy").unlink()
    with pytest.raises(FileNotFoundError, match="auto_lang_ann.npy"):
        CalvinDataset(CalvinDataConfig(path=str(root), use_cache=False))
    (root / "training" / "statistics.yaml").unlink()
    with pytest.raises(FileNotFoundError, match="statistics.yaml"):
        CalvinDataset(CalvinDataConfig(path=str(root), use_cache=False, lang_required=False))


def test_statistics_parse_both_bound_key_spellings(tmp_path, ds):
    s = ds.statistics()
    assert set(s) >= {"robot_obs", "act_min_bound", "act_max_bound"}
    assert (
        len(s["robot_obs"]["mean"]) == 15
        and len(s["robot_obs"]["std"]) == 15
        and len(s["act_min_bound"]) == 7
    )
    assert isinstance(s["robot_obs"]["mean"], list) and isinstance(s["act_max_bound"][0], float)
    other = write_official_calvin_split(
        tmp_path, segment_lengths=(12,), n_lang=0, validation=False, bound_keys="action", **SMALL
    )
    text = (other["training"]["dir"] / "statistics.yaml").read_text()
    assert "action_min_bound" in text and "_target_" in text
    assert parse_statistics(other["training"]["dir"] / "statistics.yaml") == s
    (other["training"]["dir"] / "statistics.yaml").write_text(text.replace("action_min_bound", "x"))
    with pytest.raises(CalvinFormatError, match="act_min_bound"):
        parse_statistics(other["training"]["dir"] / "statistics.yaml")


@pytest.mark.parametrize(
    "field,value",
    [
        ("action_chunk", 0),
        ("foresight", -1),
        ("goal_p", 0.0),
        ("goal_max", 5),
        ("goal_offset_mode", "both"),
        ("use_cache", "yes"),
    ],
)
def test_config_validation_names_field_and_value(field, value):
    with pytest.raises(ValueError, match=rf"{field}.*{value!r}"):
        CalvinDataConfig(path="x", **{field: value})
