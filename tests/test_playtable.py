"""Specs of the play table env, config, oracle, symbolic layer, language and CALVIN writer."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from platform.calvin import rules as R
from platform.config.playtable import PlayTableConfig
from platform.envs.playtable import states as ST
from platform.envs.playtable import tasks as T
from platform.envs.playtable.env import PlayTableEnv
from platform.envs.playtable.language import TRAIN_INSTRUCTIONS, VAL_INSTRUCTIONS

SMALL = dict(image_size_static=64, image_size_gripper=32)


@pytest.fixture(scope="module")
def env():
    e = PlayTableEnv(PlayTableConfig(**SMALL))
    yield e
    e.close()


def test_config_rejects_bad_values_naming_the_field():
    with pytest.raises(ValueError, match="task_set"):
        PlayTableConfig(task_set="some")
    with pytest.raises(ValueError, match="image_size_static"):
        PlayTableConfig(image_size_static=0)
    with pytest.raises(ValueError, match="sim_freq"):
        PlayTableConfig(sim_freq=100, control_freq=30)
    with pytest.raises(ValueError, match="simple_visuals"):
        PlayTableConfig(simple_visuals="yes")
    assert PlayTableConfig.from_dict(PlayTableConfig().to_dict()) == PlayTableConfig()


def test_observation_layout_dtypes_and_shapes(env):
    obs = env.reset(seed=3)
    assert obs["rgb_static"].shape == (64, 64, 3) and obs["rgb_static"].dtype == np.uint8
    assert obs["rgb_gripper"].shape == (32, 32, 3) and obs["rgb_gripper"].dtype == np.uint8
    assert obs["robot_obs"].shape == (15,) and obs["robot_obs"].dtype == np.float32
    assert obs["scene_obs"].shape == (24,) and obs["scene_obs"].dtype == np.float32
    assert obs["rgb_static"].std() > 5  # the camera sees something, not a blank image
    ro = obs["robot_obs"]
    assert ro[14] == 1.0 and 0.0 <= ro[6] <= 0.081
    np.testing.assert_allclose(ro[7:14], [-1.21779124, 1.03987629, 2.11978254, -2.34205014, -0.87015899,
                                          1.64119093, 0.55344928], atol=1e-5)
    obs, info = env.step(np.array([0, 0, 0, 0, 0, 0, -1.0]), render=False)
    assert obs["robot_obs"][14] == -1.0 and not obs["rgb_static"].any()


def test_bad_actions_raise_value_error_naming_the_problem(env):
    env.reset(seed=0, render=False)
    with pytest.raises(ValueError, match="gripper"):
        env.step(np.array([0, 0, 0, 0, 0, 0, 0.5]))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(6))


def test_get_info_is_deep_copyable_and_complete(env):
    env.reset(seed=1, render=False)
    info = copy.deepcopy(env.get_info())
    assert set(info["joints"]) == {"base__slide", "base__drawer", "base__button", "base__switch"}
    assert set(info["lights"]) == {"led", "lightbulb"}
    assert set(info["blocks"]) == {"red_block", "blue_block", "pink_block"}
    for b in info["blocks"].values():
        assert b["pos"].shape == (3,) and b["orn"].shape == (4,)
        assert ("table", "base_link") in b["contacts"]  # resting on the desk
    assert "contacts" in info["robot"]


def test_same_seed_and_actions_give_identical_observations_in_fresh_envs():
    rng = np.random.default_rng(0)
    acts = [np.r_[rng.uniform(-1, 1, 6), 1.0 if i < 10 else -1.0] for i in range(20)]
    outs = []
    for _ in range(2):
        e = PlayTableEnv(PlayTableConfig(**SMALL))
        o = e.reset(seed=42)
        for a in acts:
            o, _ = e.step(a)
        outs.append(o)
        e.close()
    for k in outs[0]:
        np.testing.assert_array_equal(outs[0][k], outs[1][k])


def test_several_envs_live_in_one_process():
    a, b = PlayTableEnv(PlayTableConfig(**SMALL)), PlayTableEnv(PlayTableConfig(**SMALL))
    assert a.cid != b.cid
    a.reset(seed=0, render=False)
    b.reset(seed=0, render=False)
    for _ in range(5):
        a.step(np.array([1.0, 0, 0, 0, 0, 0, 1.0]), render=False)
    a.close()
    o, _ = b.step(np.zeros(6).tolist() + [1.0], render=False)  # b unaffected by a's close
    assert o["robot_obs"].shape == (15,)
    b.close()


def _set(env, **joints):
    import pybullet as p
    for name, v in joints.items():
        p.resetJointState(env.table, env.joint_idx[name], v, physicsClientId=env.cid)
    env._update_lights()
    return env.get_info()


@pytest.mark.parametrize("task,before,after", [
    ("open_drawer", {"base__drawer": 0.0}, {"base__drawer": 0.2}),
    ("close_drawer", {"base__drawer": 0.2}, {"base__drawer": 0.0}),
    ("move_slider_left", {"base__slide": 0.0}, {"base__slide": 0.2}),
    ("move_slider_right", {"base__slide": 0.25}, {"base__slide": 0.05}),
    ("turn_on_lightbulb", {"base__switch": 0.0}, {"base__switch": 0.088}),
    ("turn_off_lightbulb", {"base__switch": 0.088}, {"base__switch": 0.0}),
])
def test_oracle_detects_each_articulated_task_from_hand_set_joints(env, task, before, after):
    env.reset(state={"symbolic": {"led": 0, "lightbulb": 0, "slider": "right", "drawer": "closed"}}, render=False)
    start = copy.deepcopy(_set(env, **before))
    end = _set(env, **after)
    assert T.TaskOracle().get_task_info(start, end) == {task}
    assert T.TaskOracle().get_task_info_for_set(start, end, {task, "turn_on_led"}) == {task}


def test_oracle_detects_led_toggle_on_button_press_and_ignores_small_moves(env):
    env.reset(state={"symbolic": {"led": 0, "lightbulb": 0, "slider": "right", "drawer": "closed"}}, render=False)
    start = copy.deepcopy(env.get_info())
    pressed = copy.deepcopy(_set(env, base__button=0.02))
    assert T.TaskOracle().get_task_info(start, pressed) == {"turn_on_led"}
    _set(env, base__button=0.0)
    again = _set(env, base__button=0.02)
    assert T.TaskOracle().get_task_info(pressed, again) == {"turn_off_led"}
    env.reset(state={"symbolic": {"led": 0, "lightbulb": 0, "slider": "right", "drawer": "closed"}}, render=False)
    start = copy.deepcopy(env.get_info())
    end = _set(env, base__drawer=0.10, base__slide=0.14, base__switch=0.04, base__button=0.009)
    assert T.TaskOracle().get_task_info(start, end) == set()


def test_symbolic_round_trip_through_scene_obs_and_env(env):
    rng = np.random.default_rng(0)
    states = R.articulated_states()
    assert len(states) == 16
    for sym in states:
        so = ST.scene_obs_from_symbolic(sym, rng)
        assert ST.symbolic_from_scene_obs(so, blocks=False) == sym
        obs = env.reset(state={"symbolic": sym}, render=False)
        assert ST.symbolic_from_scene_obs(obs["scene_obs"], blocks=False) == sym
        xy = so[6:24].reshape(3, 6)[:, :2]
        assert min(np.linalg.norm(xy[i] - xy[j]) for i in range(3) for j in range(i)) >= 0.08


def test_all_192_calvin_initial_states_are_realised_physically_and_read_back():
    states = R.initial_states()
    assert len(states) == 192 and len({tuple(sorted(s.items())) for s in states}) == 192
    e = PlayTableEnv(PlayTableConfig(**SMALL, task_set="all"))
    rng = np.random.default_rng(0)
    for sym in states:
        obs = e.reset(seed=int(rng.integers(2**31)), state={"symbolic": sym}, render=False)
        assert ST.symbolic_from_scene_obs(obs["scene_obs"]) == sym
        info = e.get_info()
        for name, b in info["blocks"].items():
            surface = {"table": "base_link", "slider_left": "plank_link", "slider_right": "plank_link"}[sym[name]]
            assert b["contacts"] == [("table", surface)], (sym, name, b["contacts"])  # resting, alone
            yaw = obs["scene_obs"][11 + 6 * T.BLOCK_NAMES.index(name)]
            assert abs(yaw - np.pi / 2) <= np.pi / 8 + 1e-3
    e.close()


def test_block_states_beyond_the_initial_ones_are_realised_too():
    e = PlayTableEnv(PlayTableConfig(**SMALL, task_set="all"))
    base = {"led": 0, "lightbulb": 1, "slider": "left", "drawer": "open", "grasped": 0}
    for blocks in ({"red_block": "drawer", "blue_block": "table", "pink_block": "slider_right"},
                   {"red_block": "stacked_top", "blue_block": "stacked_bottom", "pink_block": "table"},
                   {"red_block": "table", "blue_block": "table", "pink_block": "table"}):
        obs = e.reset(seed=1, state={"symbolic": {**base, **blocks}}, render=False)
        assert ST.symbolic_from_scene_obs(obs["scene_obs"]) == {**base, **blocks}
    with pytest.raises(ValueError, match="grasped"):
        e.reset(state={"symbolic": {**base, "red_block": "grasped", "blue_block": "table", "pink_block": "table"}})
    e.close()


def test_symbolic_rules_preconditions_effects_and_categories():
    assert len(T.TASKS) == 34 and T.TASKS[0] == "rotate_red_block_right" and T.TASKS[-1] == "push_into_drawer"
    assert T.task_set("articulated") == T.ARTICULATED_TASKS and T.task_set("all") == T.TASKS
    assert set(T.ARTICULATED_TASKS) == {"open_drawer", "close_drawer", "move_slider_left", "move_slider_right",
                                        "turn_on_led", "turn_off_led", "turn_on_lightbulb", "turn_off_lightbulb"}
    assert set(T.TASK_CATEGORIES) == {"drawer", "slider", "led", "lightbulb", "rotate", "push", "lift", "place",
                                      "stack", "unstack", "push_into_drawer"}
    # CALVIN's 11 categories: rotate and push share one, the four light tasks share one
    assert len({s.calvin_category for s in T.TASK_SPECS.values()}) == 11
    assert T.TASK_SPECS["turn_on_led"].calvin_category == T.TASK_SPECS["turn_off_lightbulb"].calvin_category
    sym = {"led": 0, "lightbulb": 1, "slider": "right", "drawer": "closed"}
    assert R.is_applicable(sym, "open_drawer") and not R.is_applicable(sym, "close_drawer")
    assert R.apply_task(sym, "open_drawer") == {**sym, "drawer": "open"}
    with pytest.raises(ValueError):
        R.apply_task(sym, "turn_on_lightbulb")
    full = {**sym, "red_block": "table", "blue_block": "slider_left", "pink_block": "table", "grasped": 0}
    lifted = R.apply_task(full, "lift_red_block_table")
    assert lifted["red_block"] == "grasped" and lifted["grasped"] == 1
    assert not R.is_applicable(lifted, "open_drawer")  # nothing but place/stack with a block in hand
    assert R.apply_task(lifted, "stack_block")["pink_block"] == "stacked_bottom"
    assert R.apply_task(lifted, "place_in_slider")["red_block"] == "slider_right"  # CALVIN's rule
    assert R.is_applicable(full, "lift_blue_block_slider")  # door right: slider_left is reachable
    assert not R.is_applicable({**full, "slider": "left"}, "lift_blue_block_slider")
    with pytest.raises(ValueError, match="2 rules"):  # two blocks on the table: stack on which?
        R.apply_task({**lifted, "blue_block": "table"}, "stack_block")


def test_instructions_cover_every_task_and_share_key_words():
    for t in T.TASKS:
        assert 3 <= len(TRAIN_INSTRUCTIONS[t]) <= 5
        assert VAL_INSTRUCTIONS[t] not in TRAIN_INSTRUCTIONS[t]
    assert "drawer" in VAL_INSTRUCTIONS["open_drawer"] and "open" in VAL_INSTRUCTIONS["open_drawer"]
    assert "left" in VAL_INSTRUCTIONS["move_slider_left"] and "sliding door" in VAL_INSTRUCTIONS["move_slider_left"]
    assert "button" in VAL_INSTRUCTIONS["turn_on_led"] and "led" in VAL_INSTRUCTIONS["turn_on_led"]
    assert "switch" in VAL_INSTRUCTIONS["turn_on_lightbulb"] and "light bulb" in VAL_INSTRUCTIONS["turn_on_lightbulb"]


def test_validation_sentences_are_held_out_from_every_training_sentence():
    assert set(TRAIN_INSTRUCTIONS) == set(VAL_INSTRUCTIONS) == set(T.TASKS)
    train = [s.lower() for ss in TRAIN_INSTRUCTIONS.values() for s in ss]
    assert len(train) == len(set(train)), "a training sentence is used for two tasks"
    assert not {v.lower() for v in VAL_INSTRUCTIONS.values()} & set(train)
    assert len(set(VAL_INSTRUCTIONS.values())) == 34
    # CALVIN's validation wording (docs/calvin.md, "Validation sentences")
    assert VAL_INSTRUCTIONS["rotate_red_block_right"] == "take the red block and rotate it to the right"
    assert VAL_INSTRUCTIONS["push_into_drawer"] == "slide the block that it falls into the drawer"
    for t in T.TASKS:
        for color in ("red", "blue", "pink"):
            if color in t:
                assert all(color in s for s in TRAIN_INSTRUCTIONS[t]) and color in VAL_INSTRUCTIONS[t]


def _synthetic_info(drawer: float = 0.0, led: int = 0, red_x: float = 0.0) -> dict:
    """A hand-made info dict: joints, lights and a red block resting on the desk."""
    block = {"pos": np.array([red_x, 0.0, 0.455]), "orn": np.array([0, 0, 0, 1.0]), "lin_vel": np.zeros(3),
             "ang_vel": np.zeros(3), "contacts": [("table", "base_link")]}
    other = {**block, "pos": np.array([0.5, 0.5, 0.455])}
    return {"joints": {"base__slide": 0.0, "base__drawer": drawer, "base__button": 0.0, "base__switch": 0.0},
            "lights": {"led": {"logical_state": led}, "lightbulb": {"logical_state": 0}},
            "blocks": {"red_block": block, "blue_block": other, "pink_block": other},
            "robot": {"contacts": []}}


def test_windows_are_labelled_as_calvins_annotator_does():
    from platform.envs.playtable.collector import label_window

    # frames 0-9: drawer opens (done by frame 6); frames 10-19: red block pushed right (done by 16)
    infos = [_synthetic_info(drawer=min(0.2, 0.03 * k)) for k in range(10)]
    infos += [_synthetic_info(drawer=0.2, red_x=min(0.15, 0.02 * k)) for k in range(10)]
    oracle = T.TaskOracle()
    assert oracle.get_task_info(infos[0], infos[19]) == {"open_drawer", "push_red_block_right"}
    assert label_window(infos, 0, 7, "open_drawer", oracle) == (0, 7)
    assert label_window(infos, 10, 17, "push_red_block_right", oracle) == (10, 17)
    # a window reaching back over the drawer opening holds two tasks: no label
    assert label_window(infos, 0, 19, "push_red_block_right", oracle) is None
    # a window in which the task is not complete yet: no label
    assert label_window(infos, 10, 13, "push_red_block_right", oracle) is None
    # windows are at most 64 frames long and start no earlier than the task
    long = [_synthetic_info()] * 100 + [_synthetic_info(led=1)]
    assert label_window(long, 5, 100, "turn_on_led", oracle) == (37, 100)
    # CALVIN's other clause: a task already done 16 frames before the window's end is no label
    late = [_synthetic_info()] * 10 + [_synthetic_info(led=1)] * 30
    assert label_window(late, 0, 25, "turn_on_led", oracle) == (0, 25)  # done at 10 > 25 - 16
    assert label_window(late, 0, 26, "turn_on_led", oracle) is None  # done at 10 = 26 - 16


def test_writer_writes_calvin_npz_and_metadata(tmp_path):
    from platform.data.calvin_writer import CalvinSplitWriter, write_split_metadata
    w = CalvinSplitWriter(tmp_path, start_frame_id=10)
    frame = {"rgb_static": np.zeros((8, 8, 3), np.uint8), "rgb_gripper": np.zeros((4, 4, 3), np.uint8),
             "actions": np.ones(7), "rel_actions": np.zeros(7), "robot_obs": np.zeros(15), "scene_obs": np.zeros(24)}
    assert [w.add_frame(frame) for _ in range(3)] == [10, 11, 12]
    assert w.end_episode() == (10, 12)
    with pytest.raises(ValueError, match="robot_obs"):
        w.add_frame({**frame, "robot_obs": np.zeros(14)})
    write_split_metadata(tmp_path, w.segments, [(10, 12, "open_drawer", "open the drawer")],
                         embed_text=lambda xs: np.ones((len(xs), 5)))
    z = np.load(tmp_path / "episode_0000011.npz")
    assert z["actions"].dtype == np.float32 and z["rgb_static"].dtype == np.uint8
    ann = np.load(tmp_path / "lang_annotations/auto_lang_ann.npy", allow_pickle=True).item()
    assert ann["language"]["emb"].shape == (1, 1, 5) and ann["info"]["indx"] == [(10, 12)]
    assert np.load(tmp_path / "scene_info.npy", allow_pickle=True).item() == {"playtable": [10, 12]}
