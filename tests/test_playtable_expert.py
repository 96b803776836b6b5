"""Specs of the scripted expert (>= 90% per articulated task; block tasks of every category) and
the CALVIN-format play collector (8-task and 34-task settings)."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from platform.calvin import rules as R
from platform.config.playtable import PlayTableConfig
from platform.envs.playtable import tasks as T
from platform.envs.playtable.collector import collect_split
from platform.envs.playtable.env import PlayTableEnv
from platform.envs.playtable.expert import ScriptedExpert

TRIALS = 10


@pytest.fixture(scope="module")
def env():
    e = PlayTableEnv(PlayTableConfig(image_size_static=32, image_size_gripper=32))
    yield e
    e.close()


def _run(env, expert, task, rng):
    expert.reset(task, rng)
    n = 0
    while not expert.done:
        env.step(expert.act(), render=False)
        n += 1
    return n


@pytest.mark.slow
@pytest.mark.parametrize("task", T.ARTICULATED_TASKS)
def test_expert_succeeds_90_percent_for_each_task_from_varied_starts(env, task):
    rng = np.random.default_rng(1000 + T.ARTICULATED_TASKS.index(task))
    expert, oracle = ScriptedExpert(env), T.TaskOracle()
    ok, lengths = 0, []
    for trial in range(TRIALS):
        states = [s for s in R.articulated_states() if R.is_applicable(s, task)]
        sym = states[int(rng.integers(len(states)))]
        env.reset(seed=int(rng.integers(2**31)), state={"symbolic": sym}, render=False)
        if trial % 2:  # start where another task left the robot
            pre = [t for t in T.ARTICULATED_TASKS if R.is_applicable(sym, t)
                   and T.TASK_SPECS[t].category != T.TASK_SPECS[task].category]
            _run(env, expert, pre[int(rng.integers(len(pre)))], rng)
        start = env.get_info()
        lengths.append(_run(env, expert, task, rng))
        ok += oracle.get_task_info(start, env.get_info()) == {task}
    assert ok >= 9, (task, ok)
    assert max(lengths) < 150


@pytest.mark.slow
def test_collector_writes_a_tiny_split_in_calvin_layout(tmp_path):
    split = tmp_path / "training"
    res = collect_split(split, PlayTableConfig(image_size_static=48, image_size_gripper=32), n_frames=360,
                        seed=3, n_parts=2, lang_fraction=0.02)
    for name in ("ep_start_end_ids.npy", "ep_lens.npy", "scene_info.npy", "statistics.yaml",
                 "lang_annotations/auto_lang_ann.npy"):
        assert (split / name).exists(), name
    files = sorted(split.glob("episode_*.npz"))
    assert len(files) == 360 and files[0].name == "episode_0000000.npz" and files[-1].name == "episode_0000359.npz"
    z = np.load(files[7])
    assert set(z.files) == {"rgb_static", "rgb_gripper", "actions", "rel_actions", "robot_obs", "scene_obs"}
    assert z["rgb_static"].shape == (48, 48, 3) and z["rgb_static"].dtype == np.uint8
    assert z["rgb_gripper"].shape == (32, 32, 3) and z["rgb_gripper"].dtype == np.uint8
    for k, n in (("actions", 7), ("rel_actions", 7), ("robot_obs", 15), ("scene_obs", 24)):
        assert z[k].shape == (n,) and z[k].dtype == np.float32
    # actions[t] is the TCP pose of frame t+1 (CALVIN)
    np.testing.assert_allclose(z["actions"][:6], np.load(files[8])["robot_obs"][:6], atol=1e-6)
    segs = np.load(split / "ep_start_end_ids.npy")
    lens = np.load(split / "ep_lens.npy")
    assert segs.shape[1] == 2 and (segs[:, 1] - segs[:, 0] + 1 == lens).all() and lens.sum() == 360
    assert segs[0, 0] == 0 and segs[-1, 1] == 359 and (segs[1:, 0] == segs[:-1, 1] + 1).all()
    assert np.load(split / "scene_info.npy", allow_pickle=True).item() == {"playtable": [0, 359]}
    ann = np.load(split / "lang_annotations/auto_lang_ann.npy", allow_pickle=True).item()
    n = len(ann["language"]["ann"])
    assert n >= 1 and res["n_annotations"] == n and len(ann["language"]["task"]) == n
    assert ann["language"]["emb"].shape == (n, 1, 384) and ann["info"]["episodes"] == []
    oracle = T.TaskOracle()
    for (s, e), task in zip(ann["info"]["indx"], ann["language"]["task"], strict=True):
        assert e - s + 1 <= 64
        assert any(a <= s and e <= b for a, b in segs), (s, e)
        so_s = np.load(split / f"episode_{s:07d}.npz")["scene_obs"]
        so_e = np.load(split / f"episode_{e:07d}.npz")["scene_obs"]
        assert oracle.get_task_info(T.info_from_scene_obs(so_s), T.info_from_scene_obs(so_e)) == {task}
    stats = yaml.safe_load((split / "statistics.yaml").read_text())
    assert stats["robot_obs"][0]["_target_"] == "calvin_agent.utils.transforms.NormalizeVector"
    assert len(stats["robot_obs"][0]["mean"]) == 15 and len(stats["scene_obs"][0]["std"]) == 24
    assert len(stats["act_min_bound"]) == 7 and len(stats["act_max_bound"]) == 7


@pytest.mark.slow
def test_home_returns_start_tasks_near_the_reset_pose_and_dart_noise_keeps_labels_clean(tmp_path):
    from platform.envs.playtable.collector import collect_part

    cfg = PlayTableConfig(image_size_static=32, image_size_gripper=32)
    plain = collect_part(tmp_path / "a", cfg, seed=5, n_frames=400, start_frame_id=0)
    noisy = collect_part(tmp_path / "b", cfg, seed=5, n_frames=400, start_frame_id=0,
                         home_prob=1.0, action_noise=0.3)
    assert noisy.task_segments, "the noisy expert must still complete tasks"

    def frame(d, i):
        return np.load(d / f"episode_{i:07d}.npz")

    home = frame(tmp_path / "b", 0)["robot_obs"][:3]
    starts = [s for s, _, _ in noisy.task_segments[1:]]
    near = [s for s in starts if np.abs(frame(tmp_path / "b", s)["robot_obs"][:3] - home).max() < 0.05]
    assert near, "with home_prob=1 later tasks start near the reset pose"
    # DART: executed actions are noisy, so replaying the recorded (clean) labels diverges ...
    f0 = [frame(tmp_path / "b", i)["robot_obs"] for i in range(60)]
    labels = np.stack([frame(tmp_path / "b", i)["rel_actions"] for i in range(60)])
    assert np.all(np.abs(labels) <= 1.0) and set(np.unique(labels[:, 6])) <= {-1.0, 1.0}
    env = PlayTableEnv(cfg)
    env.reset(state={"robot_obs": f0[0], "scene_obs": frame(tmp_path / "b", 0)["scene_obs"]}, render=False)
    for a in labels[:59]:
        obs, _ = env.step(a, render=False)
    env.close()
    assert np.abs(obs["robot_obs"][:3] - f0[59][:3]).max() > 1e-4
    # ... while without noise the labels replay the recorded motion closely.
    g = [frame(tmp_path / "a", i) for i in range(60)]
    env = PlayTableEnv(cfg)
    env.reset(state={"robot_obs": g[0]["robot_obs"], "scene_obs": g[0]["scene_obs"]}, render=False)
    for f in g[:59]:
        obs, _ = env.step(f["rel_actions"], render=False)
    env.close()
    assert np.abs(obs["robot_obs"][:3] - g[59]["robot_obs"][:3]).max() < 2e-3
    assert plain.n_frames == noisy.n_frames == 400


# two tasks of each block category, the rest of CALVIN's categories once
BLOCK_TASKS = ("rotate_red_block_left", "rotate_pink_block_right", "push_blue_block_right", "push_red_block_left",
               "lift_pink_block_table", "lift_red_block_slider", "lift_blue_block_drawer", "place_in_slider",
               "place_in_drawer", "stack_block", "unstack_block", "push_into_drawer", "move_slider_left",
               "turn_on_led")


@pytest.fixture(scope="module")
def env34():
    e = PlayTableEnv(PlayTableConfig(image_size_static=32, image_size_gripper=32, task_set="all"))
    yield e
    e.close()


@pytest.mark.slow
def test_expert_solves_block_tasks_of_every_category_on_the_34_task_table(env34):
    from platform.envs.playtable.trials import trial

    expert = ScriptedExpert(env34)
    failures = []
    for task in BLOCK_TASKS:
        rng = np.random.default_rng([7, T.TASKS.index(task)])
        for _ in range(2):
            r = trial(env34, expert, task, rng)
            if not r["ok"]:
                failures.append((task, r["start"]))
    assert len(failures) <= 1, failures  # >= 96% of 28 trials; the benchmark runs 20 per task


@pytest.mark.slow
def test_34_task_collector_labels_block_tasks_with_exactly_one_task_windows(tmp_path):
    from platform.envs.playtable.collector import collect_part

    cfg = PlayTableConfig(image_size_static=32, image_size_gripper=32, task_set="all")
    res = collect_part(tmp_path / "training", cfg, seed=2, n_frames=500, start_frame_id=0, tasks_per_episode=6)
    done = {t for _, _, t in res.task_segments}
    assert done - set(T.ARTICULATED_TASKS), f"no block task completed: {done}"
    assert res.windows and all(t in T.TASKS for _, _, t in res.windows)
    for ws, we, task in res.windows:
        assert 0 <= we - ws < 64
        assert any(s <= ws and we <= e for s, e in res.segments)
        assert any(s <= ws <= c <= we and t == task for s, c, t in res.task_segments)


# official chains (seed 0) the expert once failed, each for a different reason: a block landing
# deep in the drawer (50), an IK stall into the cabinet (56, 161), the button housing or LED in
# a push's way (57, 261, 352, 924), the switch rail (92), a stack beside the button (16), a
# wrist turn after the drawer (419), a neighbour and the door handle (501)
ONCE_FAILED_CHAINS = (16, 50, 56, 57, 92, 161, 261, 352, 419, 501, 924)


@pytest.mark.slow
def test_expert_completes_official_chains_it_once_failed(env34):
    from platform.envs.playtable.trials import run_official_chain

    results = {i: run_official_chain(env34, ScriptedExpert(env34), i) for i in ONCE_FAILED_CHAINS}
    failed = {i: r for i, r in results.items() if r[1] is not None}
    assert not failed, failed
