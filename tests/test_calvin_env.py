"""The official calvin_env adapter. The symbolic -> physical reset is checked everywhere; tests
that build the simulator skip cleanly unless `calvin_env` is importable (README, Official CALVIN).
"""

from __future__ import annotations

import contextlib

import numpy as np
import pytest

from platform.calvin import rules as CR
from platform.calvin import sequences as CS
from platform.config.calvin import CalvinEnvConfig
from platform.envs.calvin_env import (
    BLOCK_SLIDER_LEFT,
    BLOCK_SLIDER_RIGHT,
    BLOCK_TABLE,
    NEUTRAL_ROBOT_OBS,
    calvin_reset_state,
    load_val_instructions,
)


@contextlib.contextmanager
def _temp_seed(seed: int):
    """CALVIN's evaluation/utils.py temp_seed: the global legacy stream, restored afterwards."""
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def _calvin_style(cond: dict) -> tuple[np.ndarray, np.ndarray]:
    """get_env_state_for_initial_condition written the way CALVIN writes it (global numpy)."""
    table = [BLOCK_TABLE[0].copy(), BLOCK_TABLE[1].copy()]
    with _temp_seed(CS.initial_condition_seed(cond)):
        np.random.shuffle(table)
        so = np.zeros(24)
        if cond["slider"] == "left":
            so[0] = 0.28
        if cond["drawer"] == "open":
            so[1] = 0.22
        if cond["lightbulb"] == 1:
            so[3] = 0.088
        so[4], so[5] = cond["lightbulb"], cond["led"]
        side = {"slider_right": BLOCK_SLIDER_RIGHT, "slider_left": BLOCK_SLIDER_LEFT}
        so[6:9] = side.get(cond["red_block"], table[0])
        so[11] = np.random.uniform(np.pi / 2 - np.pi / 8, np.pi / 2 + np.pi / 8)
        if cond["blue_block"] in side:
            so[12:15] = side[cond["blue_block"]]
        else:
            so[12:15] = table[1] if cond["red_block"] == "table" else table[0]
        so[17] = np.random.uniform(np.pi / 2 - np.pi / 8, np.pi / 2 + np.pi / 8)
        so[18:21] = side.get(cond["pink_block"], table[1])
        so[23] = np.random.uniform(np.pi / 2 - np.pi / 8, np.pi / 2 + np.pi / 8)
    return NEUTRAL_ROBOT_OBS.copy(), so


def test_reset_state_matches_calvins_construction_for_all_192_states():
    for cond in CR.initial_states():
        robot, scene = calvin_reset_state(cond)
        want_robot, want_scene = _calvin_style(cond)
        np.testing.assert_array_equal(robot, want_robot)
        np.testing.assert_array_equal(scene, want_scene)
        # two blocks never share a spot; yaw in pi/2 +- pi/8
        xyz = scene[6:24].reshape(3, 6)[:, :3]
        assert len({tuple(p) for p in xyz}) == 3
        assert np.all(np.abs(scene[[11, 17, 23]] - np.pi / 2) <= np.pi / 8)


def test_reset_state_is_seeded_by_the_state_and_overridable():
    cond = CR.initial_states()[7]
    a, b = calvin_reset_state(cond)[1], calvin_reset_state(dict(cond))[1]
    np.testing.assert_array_equal(a, b)
    c = calvin_reset_state(cond, seed=CS.initial_condition_seed(cond) + 1)[1]
    assert not np.array_equal(a[[11, 17, 23]], c[[11, 17, 23]])


def test_validation_sentences_load_from_yaml_or_embeddings(tmp_path):
    (tmp_path / "val.yaml").write_text("open_drawer: ['pull the handle to open the drawer']\n"
                                       "turn_on_led: press the button to turn on the led light\n")
    assert load_val_instructions(tmp_path / "val.yaml") == {
        "open_drawer": "pull the handle to open the drawer",
        "turn_on_led": "press the button to turn on the led light"}
    np.save(tmp_path / "embeddings.npy", {"close_drawer": {"emb": np.zeros((2, 1, 4)),
                                                            "ann": ["push the handle", "other"]}},
            allow_pickle=True)
    assert load_val_instructions(tmp_path / "embeddings.npy") == {"close_drawer": "push the handle"}
    with pytest.raises(FileNotFoundError, match="missing.yaml"):
        load_val_instructions(tmp_path / "missing.yaml")
    with pytest.raises(ValueError, match="calvin_scene_"):
        CalvinEnvConfig(scene="D")


# ---- the real simulator (skips when calvin_env is absent) ------------------------------------
@pytest.fixture(scope="module")
def adapter():
    pytest.importorskip("calvin_env")
    from platform.envs.calvin_env import CalvinEnvAdapter

    env = CalvinEnvAdapter(CalvinEnvConfig())
    yield env
    env.close()


@pytest.mark.slow
def test_adapter_resets_to_a_symbolic_state_and_steps(adapter):
    cond = CS.get_sequence(0)[0]
    obs = adapter.reset(state={"symbolic": cond})
    assert obs["rgb_static"].shape == (200, 200, 3) and obs["rgb_static"].dtype == np.uint8
    assert obs["rgb_gripper"].shape == (84, 84, 3)
    assert obs["robot_obs"].shape == (15,) and obs["scene_obs"].shape == (24,)
    want = calvin_reset_state(cond)[1]
    np.testing.assert_allclose(obs["scene_obs"][:6], want[:6], atol=1e-3)  # joints and lights
    np.testing.assert_allclose(obs["scene_obs"][6:9], want[6:9], atol=2e-2)  # red block placed
    obs2, info = adapter.step(np.r_[np.zeros(6), 1.0])
    assert "scene_info" in info and "robot_info" in info
    with pytest.raises(ValueError, match="gripper"):
        adapter.step(np.r_[np.zeros(6), 0.5])


@pytest.mark.slow
@pytest.mark.parametrize("change, task, joint, value", [
    ({"drawer": "closed"}, "open_drawer", "base__drawer", 0.20),
    # LED on from the symbolic state: ONE press turns it off (calvin_env HEAD's button reset
    # fix; at the calvin submodule pin 1431a46 it took two, docs/calvin.md, "Version skew")
    ({"led": 1}, "turn_off_led", "base__button", 0.02),
    ({"lightbulb": 0}, "turn_on_lightbulb", "base__switch", 0.088),
    ({"lightbulb": 1}, "turn_off_lightbulb", "base__switch", 0.0),
])
def test_calvin_oracle_fires_through_the_worker_when_a_joint_is_moved(adapter, change, task,
                                                                        joint, value):
    import pybullet as p

    from platform.eval.workers import ChainWorker

    worker = ChainWorker(lambda: (adapter, adapter.oracle))
    cond = dict(CR.initial_states()[0], **change)
    worker.start_chain(cond, CS.initial_condition_seed(cond))
    worker.start_task(task)
    idle = np.tile(np.r_[np.zeros(6), 1.0], (3, 1))
    assert worker.run_chunk(idle, 3)[1:] == (False, 3)  # nothing happens by itself
    j = next(o for o in adapter.env.scene.doors + adapter.env.scene.buttons
             + adapter.env.scene.switches if o.name == joint)
    p.resetJointState(j.uid, j.joint_index, value, physicsClientId=adapter.env.cid)
    assert worker.run_chunk(idle, 3)[1:] == (True, 1)  # reported on the first step after


@pytest.mark.slow
def test_step_without_rendering_follows_the_same_physics(adapter):
    import pybullet as p

    cond = CS.get_sequence(0)[0]
    rng = np.random.default_rng(0)
    actions = [np.r_[rng.uniform(-1, 1, 6), -1.0 if i >= 4 else 1.0] for i in range(8)]
    adapter.reset(state={"symbolic": cond})
    # two resets to one state differ by ~1e-4 m (pybullet's contact warm-start carries over),
    # so each run also restores the physics snapshot taken after the first reset
    snapshot = p.saveState(physicsClientId=adapter.env.cid)
    runs = []
    for render in (True, False):
        adapter.reset(state={"symbolic": cond})
        p.restoreState(snapshot, physicsClientId=adapter.env.cid)
        obs = [adapter.step(a, render=render)[0] for a in actions]
        runs.append(obs)
    for shown, blind in zip(*runs, strict=True):
        np.testing.assert_array_equal(shown["robot_obs"], blind["robot_obs"])
        np.testing.assert_array_equal(shown["scene_obs"], blind["scene_obs"])
        assert blind["rgb_static"].shape == shown["rgb_static"].shape and not blind["rgb_static"].any()
    assert runs[0][-1]["rgb_static"].any()


@pytest.mark.slow
def test_protocol_runs_official_chains_on_calvin_env(adapter):
    from platform.envs.calvin_env import CalvinEnvFactory
    from platform.eval.chains import official_chains
    from platform.eval.protocol import run_chains
    from platform.eval.workers import WorkerPool

    def idle(obs, texts, noise):
        out = np.zeros((len(texts), 10, 7), dtype=np.float32)
        out[..., 6] = 1.0
        return out

    pool = WorkerPool(lambda: (CalvinEnvFactory(CalvinEnvConfig()),), 1, use_ray=False)
    out = run_chains(official_chains(2), pool, idle, (10, 7), lambda t: t, 20, 10, seed=0,
                     progress=False)
    assert out["metrics"]["eval/num_chains"] == 2 and out["metrics"]["eval/sr_1"] == 0.0
