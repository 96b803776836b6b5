"""The LeRobot reader: datasets written here in the v3.0 (and v2.1) format, read back into
windows, goals, MGF targets and sparse language labels, checked against the frames written;
errors that name the file and key; MDT training on one with a falling loss."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("av")
pytest.importorskip("pyarrow")

from platform import benchmarks  # noqa: E402
from platform.config import ConfigError, dump_yaml, from_yaml, load_config  # noqa: E402
from platform.config.lerobot import LeRobotDataConfig  # noqa: E402
from platform.data import keys as K  # noqa: E402
from platform.data.batching import PlayBatchSampler  # noqa: E402
from platform.data.lerobot import LeRobotDataset, LeRobotFormatError  # noqa: E402
from platform.data.lerobot_writer import LOSSLESS, Episode, write_lerobot_dataset  # noqa: E402

STATIC, WRIST = "observation.images.top", "observation.images.wrist"
LENGTHS = (40, 36, 44)
TASKS = ("pick up the red block", "open the drawer", "pick up the red block")


def make_episode(e: int, n: int, task: str, size: tuple[int, int] = (32, 48), wrist: int = 24) -> Episode:
    """Frame k of episode e: static red = k, green = 60 e; wrist blue = 5 k; state (e, k, ...);
    action (e, k / 100, ..., +-1): every value says where it came from."""
    static = np.zeros((n, *size, 3), np.uint8)
    static[..., 0] = np.arange(n)[:, None, None]
    static[..., 1] = 60 * e
    static[:, : size[0] // 2, :, 2] = 200  # some spatial structure
    grip = np.zeros((n, wrist, wrist, 3), np.uint8)
    grip[..., 2] = 5 * np.arange(n)[:, None, None]
    state = np.stack([np.full(n, e), np.arange(n), *np.random.default_rng(e).normal(size=(4, n))], 1)
    k = np.arange(n) / 100
    action = np.stack([np.full(n, e / 10), k, -k, k * 2, np.sin(k * 10), np.cos(k * 10),
                       np.where(np.arange(n) < n // 2, 1.0, -1.0)], 1)
    return Episode({STATIC: static, WRIST: grip}, {"observation.state": state, "action": action}, task)


def episodes() -> list[Episode]:
    """The three episodes of the standard fixture (two tasks)."""
    return [make_episode(e, n, t) for e, (n, t) in enumerate(zip(LENGTHS, TASKS, strict=True))]


@pytest.fixture(scope="module")
def v3_dir(tmp_path_factory) -> Path:
    """Three episodes, two tasks, two cameras; two episodes per data and video file."""
    return write_lerobot_dataset(tmp_path_factory.mktemp("lerobot") / "ds", episodes(), episodes_per_file=2,
                                 **LOSSLESS)


def config(root: Path, **kw) -> LeRobotDataConfig:
    """The reader on `root`, frames as stored, T = 5, v = 3."""
    return LeRobotDataConfig(path=str(root), resize=False, action_chunk=5, foresight=3, **kw)


def local(ds: LeRobotDataset, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(episode index, frame index within it) of global frame ids."""
    rows = ds.episode_of(frames)
    return np.asarray(ds.episodes)[rows], frames - ds.ep_start[rows]


def test_reader_decodes_the_written_frames_exactly(v3_dir: Path) -> None:
    ds = LeRobotDataset(config(v3_dir))
    assert ds.meta.version == "v3.0" and ds.episodes == [0, 1, 2]
    assert ds.num_frames == sum(LENGTHS) and ds.len_vis == sum(n - 4 for n in LENGTHS)
    written = episodes()
    # lossless libx264rgb: every pixel of both cameras comes back as written
    assert np.array_equal(ds._arrays["rgb_static"], np.concatenate([e.frames[STATIC] for e in written]))
    assert np.array_equal(ds._arrays["rgb_gripper"], np.concatenate([e.frames[WRIST] for e in written]))
    state = np.concatenate([e.vectors["observation.state"] for e in written]).astype(np.float32)
    assert ds.robot_obs.shape == (sum(LENGTHS), 15)
    np.testing.assert_array_equal(ds.robot_obs[:, :6], state)
    assert not ds.robot_obs[:, 6:].any()  # zero-padded to MDT's 15
    assert ds.statistics()["robot_obs"]["mean"][1] == pytest.approx(float(state[:, 1].mean()), rel=1e-6)


def test_windows_hold_the_actions_of_frames_t_to_t_plus_T_of_their_episode(v3_dir: Path) -> None:
    ds = LeRobotDataset(config(v3_dir))
    written = episodes()
    t = ds.vis_start(np.arange(ds.len_vis))
    b = ds.sample_batch(t, np.random.default_rng(0))
    ep, k = local(ds, t)
    for i in range(len(t)):
        want = written[ep[i]].vectors["action"][k[i] : k[i] + 5]
        np.testing.assert_allclose(b[K.ACTIONS][i], want.astype(np.float32))
    assert np.all(k + 4 < np.asarray(LENGTHS)[ep])  # no window crosses an episode's end
    assert np.array_equal(b[K.RGB_STATIC][:, 0, 0, 0], k) and np.array_equal(b[K.RGB_STATIC][:, 0, 0, 1], 60 * ep)
    assert np.array_equal(b[K.FRAME_ID], t) and not b[K.HAS_LANG].any() and set(b[K.LANG_TEXT]) == {""}
    np.testing.assert_array_equal(b[K.ROBOT_OBS][:, 1], k)


@pytest.mark.parametrize("goal_mode", ["final", "geometric"])
def test_goals_and_mgf_future_frames_come_from_the_same_episode(v3_dir: Path, goal_mode: str) -> None:
    ds = LeRobotDataset(config(v3_dir, goal_mode=goal_mode, goal_min=5, goal_max=30))
    t = ds.vis_start(np.arange(ds.len_vis))
    b = ds.sample_batch(t, np.random.default_rng(1))
    ep, k = local(ds, t)
    last = np.asarray(LENGTHS)[ep] - 1
    for name in (K.GOAL_RGB_STATIC, K.FUTURE_RGB_STATIC):
        assert np.array_equal(b[name][:, 0, 0, 1], 60 * ep), name  # the same episode
    np.testing.assert_array_equal(b[K.FUTURE_RGB_STATIC][:, 0, 0, 0], np.minimum(k + 3, last))
    np.testing.assert_array_equal(b[K.FUTURE_RGB_GRIPPER][:, 0, 0, 2], 5 * np.minimum(k + 3, last))
    goal = b[K.GOAL_RGB_STATIC][:, 0, 0, 0].astype(int)
    if goal_mode == "final":
        np.testing.assert_array_equal(goal, last)
    else:
        assert np.all((goal == last) | ((goal - k >= 5) & (goal - k <= 30)))
        assert np.all(goal > k)


def test_language_labels_keep_a_seeded_fraction_per_task(tmp_path: Path) -> None:
    tasks = ["stack the blocks", "push the slider"]
    eps = [make_episode(e, 12, tasks[e % 2]) for e in range(10)]
    a = write_lerobot_dataset(tmp_path / "a", eps, episodes_per_file=3)
    b = write_lerobot_dataset(tmp_path / "b", eps, episodes_per_file=1000)  # other file grouping
    ds = LeRobotDataset(config(a, lang_fraction=0.3, split_seed=4))
    per_task = {t: [ds.episodes[ds.run_episode[i]] for i in np.flatnonzero(ds.run_labelled) if ds.run_text[i] == t]
                for t in tasks}
    assert {t: len(v) for t, v in per_task.items()} == {t: math.ceil(0.3 * 5) for t in tasks}
    assert all(e % 2 == tasks.index(t) for t, v in per_task.items() for e in v)  # its own task's episodes
    same = LeRobotDataset(config(b, lang_fraction=0.3, split_seed=4))
    assert np.array_equal(same.run_labelled, ds.run_labelled)  # file order plays no part
    # a task's split does not depend on which other tasks the dataset holds
    only = LeRobotDataset(config(a, lang_fraction=0.3, split_seed=4, episodes=(0, 2, 4, 6, 8)))
    assert [only.episodes[only.run_episode[i]] for i in np.flatnonzero(only.run_labelled)] == per_task[tasks[0]]
    # labelled windows carry their task string and stay inside their run
    batch = PlayBatchSampler(ds, 4, 16, seed=0).batch(3)["lang"]
    ep, k = local(ds, batch[K.FRAME_ID])
    assert batch[K.HAS_LANG].all() and [tasks[e % 2] for e in ep] == list(batch[K.LANG_TEXT])
    assert set(ep.tolist()) <= set(per_task[tasks[0]] + per_task[tasks[1]]) and np.all(k + 4 < 12)
    assert LeRobotDataset(config(a, lang_fraction=0.0)).len_lang == 0


def test_runs_of_several_tasks_in_one_episode_are_separate_annotations(tmp_path: Path) -> None:
    e = make_episode(0, 30, "")
    e.tasks = ["open the drawer"] * 12 + ["close the drawer"] * 18
    ds = LeRobotDataset(config(write_lerobot_dataset(tmp_path / "ds", [e])))
    assert ds.lang_text == ["open the drawer", "close the drawer"]
    assert ds.lang_start.tolist() == [0, 12] and ds.lang_last_start.tolist() == [7, 25]
    assert ds.instruction_at(np.array([11, 12])) == ["open the drawer", "close the drawer"]


def test_v21_layout_and_png_image_features_read_the_same_frames(v3_dir: Path, tmp_path: Path) -> None:
    ref = LeRobotDataset(config(v3_dir))
    v21 = LeRobotDataset(config(write_lerobot_dataset(tmp_path / "v21", episodes(), version="v2.1", **LOSSLESS)))
    assert v21.meta.version == "v2.1" and (tmp_path / "v21/meta/episodes.jsonl").is_file()
    png = LeRobotDataset(config(write_lerobot_dataset(tmp_path / "png", episodes(), image_keys=(WRIST,),
                                                      **LOSSLESS)))
    for ds in (v21, png):
        for name in ("rgb_static", "rgb_gripper"):
            assert np.array_equal(ds._arrays[name], ref._arrays[name]), name
        np.testing.assert_array_equal(ds.actions, ref.actions)
        assert ds.lang_text == ref.lang_text


def test_lerobots_default_codec_decodes_within_tolerance(tmp_path: Path) -> None:
    """SVT-AV1, yuv420p, crf 30 (lerobot's defaults) is lossy: frames come back close, and each
    row gets its own frame, not a neighbour."""
    eps = [make_episode(e, 20, "t", size=(64, 64), wrist=64) for e in range(2)]
    for e in eps:
        e.frames[STATIC][..., 0] *= 10  # frames 10 levels apart, so a neighbour cannot pass for it
    root = write_lerobot_dataset(tmp_path / "av1", eps, codec="libsvtav1", pix_fmt="yuv420p", crf=30)
    ds = LeRobotDataset(config(root))
    want = np.concatenate([e.frames[STATIC] for e in eps]).astype(int)
    got = ds._arrays["rgb_static"].astype(int)
    assert np.abs(got - want).mean() < 3.0, np.abs(got - want).mean()  # chroma edges cost most
    red = got[:, 32:, :, 0].mean(axis=(1, 2))  # below the blue edge
    assert np.all(np.abs(red - want[:, 40, 0, 0]) < 5), red - want[:, 40, 0, 0]  # half a step


def test_frames_are_resized_once_into_a_reused_cache(v3_dir: Path, monkeypatch) -> None:
    cfg = LeRobotDataConfig(path=str(v3_dir), image_size_static=24, image_size_gripper=16, action_chunk=5)
    ds = LeRobotDataset(cfg)
    assert ds._arrays["rgb_static"].shape == (sum(LENGTHS), 24, 24, 3)
    assert ds._arrays["rgb_gripper"].shape == (sum(LENGTHS), 16, 16, 3)
    assert np.array_equal(ds._arrays["rgb_static"][:, 20, 5, 0], local(ds, np.arange(ds.num_frames))[1])

    def no_decoding(*args, **kwargs):
        raise AssertionError("the cache should have been reused")

    monkeypatch.setattr("platform.data.lerobot.decode_video_rows", no_decoding)
    again = LeRobotDataset(cfg)
    assert again._cache_path == ds._cache_path
    assert np.array_equal(again._arrays["rgb_static"], ds._arrays["rgb_static"])


def test_holdout_episodes_are_kept_out_of_training(v3_dir: Path) -> None:
    train = LeRobotDataset(config(v3_dir, holdout_episodes=(1,)))
    held = LeRobotDataset(config(v3_dir, holdout_episodes=(1,)), split="eval")
    train_eps = set(local(train, train.vis_start(np.arange(train.len_vis)))[0].tolist())
    held_eps = set(local(held, held.vis_start(np.arange(held.len_vis)))[0].tolist())
    assert train_eps == {0, 2} and held_eps == {1}
    assert train.lang_text == [TASKS[0], TASKS[2]]
    assert train.statistics() == held.statistics()  # the training episodes' statistics


def test_errors_name_the_file_and_the_key(v3_dir: Path, tmp_path: Path) -> None:
    (tmp_path / "nowhere").mkdir()
    with pytest.raises(LeRobotFormatError, match=r"nowhere/meta/info.json: not found"):
        LeRobotDataset(config(tmp_path / "nowhere"))
    with pytest.raises(LeRobotFormatError, match=r"info.json: camera feature 'observation.images.side' "
                                                 r"\(data.lerobot.gripper_key\) not in features.*wrist"):
        LeRobotDataset(config(v3_dir, gripper_key="observation.images.side"))
    with pytest.raises(LeRobotFormatError, match=r"info.json: vector feature 'actions' \(data.lerobot.action_key\)"
                                                 r".*\['action', 'observation.state'\]"):
        LeRobotDataset(config(v3_dir, action_key="actions"))
    with pytest.raises(LeRobotFormatError, match=r"camera feature 'action' .* has dtype 'float32'"):
        LeRobotDataset(config(v3_dir, static_key="action"))
    with pytest.raises(LeRobotFormatError, match=r"state_indices \[2, 9\]: 'observation.state' has 6 entries"):
        LeRobotDataset(config(v3_dir, state_indices=(2, 9)))
    with pytest.raises(LeRobotFormatError, match=r"'action' gives 7 entries but the model takes 4 "
                                                 r"\(model.action_dim\)"):
        LeRobotDataset(config(v3_dir, action_dim=4))
    broken = tmp_path / "broken"
    shutil.copytree(v3_dir, broken, ignore=shutil.ignore_patterns(".cache_lerobot"))
    info = json.loads((broken / "meta/info.json").read_text())
    del info["fps"]
    (broken / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(LeRobotFormatError, match=r"broken/meta/info.json: missing key 'fps'"):
        LeRobotDataset(config(broken))
    info["fps"] = 10
    (broken / "meta/info.json").write_text(json.dumps(info))
    (broken / "videos/observation.images.wrist/chunk-000/file-001.mp4").unlink()
    with pytest.raises(LeRobotFormatError, match=r"file-001.mp4: video of 'observation.images.wrist' not found"):
        LeRobotDataset(config(broken))


def test_the_example_config_finalizes_from_the_model(v3_dir: Path) -> None:
    with pytest.raises(ConfigError, match="data.lerobot.path must name a LeRobot dataset root"):
        benchmarks.finalize(load_config("configs/lerobot_example.yaml"))
    cfg = benchmarks.finalize(load_config("configs/lerobot_example.yaml", [f"data.lerobot.path={v3_dir}",
                                                                           "data.lerobot.action_indices=[0,1]"]))
    lr = cfg.data.lerobot
    assert (lr.action_chunk, lr.state_dim, lr.action_dim) == (cfg.model.action_chunk, 15, 7)
    assert (lr.image_size_static, lr.image_size_gripper) == (96, 64) and lr.action_indices == (0, 1)
    assert (lr.action_norm, lr.state_norm, lr.stats_source) == ("MIN_MAX", "MEAN_STD", "auto")  # physical units
    assert from_yaml(dump_yaml(cfg)) == cfg
    assert benchmarks.metrics(cfg).primary == "eval/action_mse" and benchmarks.metrics(cfg).mode == "min"
    assert "lerobot" in benchmarks.names()


SMALL = ["model.image_size_static=32", "model.image_size_gripper=32", "model.mgf.image_size=32",
         "model.mgf.patch_size=8", "model.aug_shift_static=2", "model.aug_shift_gripper=2",
         "train.batch_vis=8", "train.batch_lang=8", "train.log_every=1", "train.checkpoint_every=100",
         "train.warmup_steps=3", "train.lr=0.001", "train.num_threads=1", "data.lerobot.eval_windows=8"]


@pytest.mark.slow
def test_mdt_trains_on_a_lerobot_dataset_with_a_falling_loss(v3_dir: Path, tmp_path: Path, torch_one_thread) -> None:
    from platform.evaluate import evaluate_checkpoint
    from platform.train import train

    cfg = benchmarks.finalize(load_config("configs/lerobot_example.yaml", SMALL + [
        f"data.lerobot.path={v3_dir}", "data.lerobot.holdout_episodes=[2]", "train.max_steps=30",
        f"output_dir={tmp_path}"]))
    losses: list[float] = []
    ckpt = train(cfg, tmp_path / "run", on_metrics=lambda m, step: losses.append(m["train/loss"]))
    assert len(losses) == 30 and all(np.isfinite(losses))
    first, last = float(np.mean(losses[:5])), float(np.mean(losses[-5:]))
    print(f"lerobot training loss: first 5 mean {first:.4f}, last 5 mean {last:.4f}")
    assert last < 0.8 * first, losses
    metrics = evaluate_checkpoint(ckpt, cfg, use_ray=False)
    assert metrics["eval/num_windows"] == 8 and np.isfinite(metrics["eval/action_mse"])
    assert {d["episode"] for d in metrics["details"]} == {2}  # scored on the held-out episode
