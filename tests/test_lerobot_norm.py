"""Normalisation as a policy contract: a LeRobot dataset in physical units (action[0] in 300..303,
action[1] in 0..371, one constant entry) trains MDT at CALVIN's loss scale and its predicted
actions come back in those units; already-normalised data (CALVIN) is left bit for bit as it was;
the statistics are read from meta/stats.json or computed, and the run says which."""

from __future__ import annotations

import copy
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("av")
pytest.importorskip("pyarrow")

from models.distill_d.config import DistillDConfig, UNetConfig  # noqa: E402
from models.mdt.config import EncoderConfig, MDTConfig, MGFConfig, TransformerConfig  # noqa: E402
from models.mt_act.config import ACTTransformerConfig, CVAEConfig, MTACTConfig  # noqa: E402
from models.policy import Goal, Observation, PlayBatch, TrainBatch  # noqa: E402
from models.registry import build_policy  # noqa: E402
from platform.config.lerobot import LeRobotDataConfig  # noqa: E402
from platform.data import keys as K  # noqa: E402
from platform.data.batching import PlayBatchSampler  # noqa: E402
from platform.data.lerobot import LeRobotDataset  # noqa: E402
from platform.data.lerobot_writer import Episode, write_lerobot_dataset  # noqa: E402
from platform.module import to_play_batch  # noqa: E402

pytestmark = pytest.mark.usefixtures("torch_one_thread")

STATIC, WRIST = "observation.images.top", "observation.images.wrist"
T, A, P = 5, 3, 3  # action chunk, action entries, state entries
LOW, HIGH = np.array([300.0, 0.0, 5.0]), np.array([303.0, 371.0, 5.0])  # entry 2 is constant
ENC = EncoderConfig(resnet_base_width=8, goal_dim=32, lang_dim=32, lang_buckets=512)


def physical_episode(e: int, n: int) -> Episode:
    """Episode e: every action entry a ramp from LOW to HIGH over the episode (entry 2 stays 5.0);
    the state carries the phase k in 0..100, the static camera shows it as red."""
    k = np.arange(n) / (n - 1)
    action = LOW + (HIGH - LOW) * k[:, None]
    state = np.stack([np.full(n, float(e)), 100 * k, np.full(n, -2.0)], 1)
    static = np.zeros((n, 32, 32, 3), np.uint8)
    static[..., 0] = (255 * k)[:, None, None]
    wrist = np.zeros((n, 32, 32, 3), np.uint8)
    wrist[..., 2] = (255 * k)[:, None, None]
    return Episode({STATIC: static, WRIST: wrist}, {"observation.state": state, "action": action},
                   "pick up the block" if e % 2 == 0 else "open the drawer")


@pytest.fixture(scope="module")
def physical_dir(tmp_path_factory) -> Path:
    """Four 24-frame episodes in physical units, written by the project's writer."""
    return write_lerobot_dataset(tmp_path_factory.mktemp("phys") / "ds",
                                 [physical_episode(e, 24) for e in range(4)])


def data_config(root: Path, **kw) -> LeRobotDataConfig:
    return LeRobotDataConfig(path=str(root), resize=False, action_chunk=T, foresight=3, action_dim=A,
                             state_dim=P, **kw)


def tiny_mdt() -> MDTConfig:
    return MDTConfig(
        image_size_static=32, image_size_gripper=32, use_proprio=True, aug_shift_static=0,
        aug_shift_gripper=0, action_dim=A, action_chunk=T, proprio_dim=P, encoder=ENC,
        transformer=TransformerConfig(dim=32, n_heads=2, n_enc_layers=1, n_dec_layers=1,
                                      attn_dropout=0.0, resid_dropout=0.0, mlp_dropout=0.0),
        mgf=MGFConfig(enabled=False, image_size=32, patch_size=8, dim=32, n_layers=1, n_heads=2),
    )


def tiny(name: str):
    """A tiny config of policy `name` (7 actions, chunk 8, 15 state entries: CALVIN's shapes)."""
    if name == "mdt":
        return dataclasses.replace(tiny_mdt(), action_dim=7, action_chunk=8, proprio_dim=15,
                                   mgf=dataclasses.replace(tiny_mdt().mgf, enabled=True))
    if name == "mt_act":
        return MTACTConfig(
            image_size_static=32, image_size_gripper=32, use_proprio=True, action_chunk=8, encoder=ENC,
            transformer=ACTTransformerConfig(dim=32, n_heads=2, n_enc_layers=1, n_dec_layers=1, ff_dim=64,
                                             attn_dropout=0.0, resid_dropout=0.0, mlp_dropout=0.0),
            cvae=CVAEConfig(dim=32, n_layers=1, n_heads=2),
            mgf=MGFConfig(enabled=False, image_size=32, patch_size=8, dim=32, n_layers=1, n_heads=2))
    return DistillDConfig(image_size_static=32, image_size_gripper=32, use_proprio=True, action_chunk=8,
                          obs_feature_dim=32, encoder=ENC, unet=UNetConfig(down_dims=(16, 32), step_embed_dim=16))


def calvin_batch(cfg, b: int = 4) -> PlayBatch:
    """Random images and CALVIN-like actions in [-1, 1] (7 entries, the gripper +-1)."""
    g = torch.Generator().manual_seed(3)

    def part(lang: bool) -> TrainBatch:
        img = lambda: torch.randint(0, 256, (b, 32, 32, 3), dtype=torch.uint8, generator=g)  # noqa: E731
        actions = torch.rand(b, cfg.action_chunk, 7, generator=g) * 2 - 1
        actions[..., 6] = torch.sign(actions[..., 6])
        return TrainBatch(obs=Observation(img(), img(), torch.randn(b, 15, generator=g)), actions=actions,
                          goal_rgb_static=img(), future_rgb_static=img(), future_rgb_gripper=img(),
                          lang=["open the drawer"] * b if lang else None)

    return PlayBatch(vis=part(False), lang=part(True))


CALVIN_STATS = {"robot_obs": {"mean": [0.1] * 15, "std": [0.5] * 15},  # statistics.yaml's layout
                "act_min_bound": [-0.43, -0.55, -0.31, -0.62, -0.71, -1.0, -1.0],
                "act_max_bound": [0.45, 0.51, 0.36, 0.58, 0.66, 1.0, 1.0]}


@pytest.mark.parametrize("name", ["mdt", "mt_act", "distill_d"])
def test_calvin_statistics_leave_loss_and_predicted_actions_bit_for_bit_unchanged(name: str) -> None:
    """No "action" entry (CALVIN, playtable, LIBERO) = IDENTITY: the same loss and actions, to
    the bit, as the policy with no action normaliser at all (the code before it existed)."""
    torch.manual_seed(0)
    policy = build_policy(name, tiny(name))
    policy.set_normalization(CALVIN_STATS)
    bare = copy.deepcopy(policy)
    bare._norm_actions = bare._unnorm_actions = lambda actions: actions  # no normaliser
    batch = calvin_batch(policy.cfg)
    obs, goal = batch.lang.obs, Goal(lang=batch.lang.lang)
    noise = torch.randn(4, policy.cfg.action_chunk, 7, generator=torch.Generator().manual_seed(5))
    out = {}
    for key, p in (("normalised", policy), ("bare", bare)):
        torch.manual_seed(1)
        p.train()
        loss, _ = p.compute_loss(batch)
        p.eval()
        out[key] = (loss.detach(), p.predict_actions(obs, goal, noise))
    assert torch.equal(out["normalised"][0], out["bare"][0])
    assert torch.equal(out["normalised"][1], out["bare"][1])
    assert out["normalised"][1].abs().max() <= 1.0


def test_min_max_and_mean_std_map_the_data_and_back_and_a_constant_entry_is_only_centred(
        physical_dir: Path) -> None:
    ds = LeRobotDataset(data_config(physical_dir))
    actions = torch.as_tensor(ds.actions)[None]  # (1, N, A)
    for mode in ("MIN_MAX", "MEAN_STD"):
        stats = ds.statistics()
        stats["action"]["mode"] = mode
        policy = build_policy("mdt", tiny_mdt())
        policy.set_normalization(stats)
        x = policy._norm_actions(actions)[0]
        assert torch.isfinite(x).all()
        assert torch.equal(x[:, 2], torch.zeros(len(x)))  # the constant 5.0: centred, not divided by 0
        if mode == "MIN_MAX":
            torch.testing.assert_close(x[:, :2].min(0).values, torch.full((2,), -1.0))
            torch.testing.assert_close(x[:, :2].max(0).values, torch.full((2,), 1.0))
        else:
            torch.testing.assert_close(x[:, :2].mean(0), torch.zeros(2), atol=1e-5, rtol=0)
            torch.testing.assert_close(x[:, :2].std(0, unbiased=False), torch.ones(2))
        torch.testing.assert_close(policy._unnorm_actions(x[None])[0], actions[0], atol=1e-4, rtol=1e-6)
        assert policy.clip_actions == (mode == "MIN_MAX")
        again = build_policy("mdt", tiny_mdt())  # a checkpoint alone restores the normaliser
        again.load_state_dict(policy.state_dict())
        assert torch.equal(again.action_loc, policy.action_loc) and again.clip_actions == policy.clip_actions
    robot = build_policy("mdt", tiny_mdt())
    robot.set_normalization(ds.statistics())  # state: MEAN_STD, the constant -2.0 unscaled
    assert robot.robot_obs_std[2] == 1.0 and robot.robot_obs_mean[2] == -2.0


def test_statistics_come_from_meta_stats_json_when_present_and_the_run_records_it(
        physical_dir: Path, tmp_path: Path) -> None:
    from platform.train import write_dataset_description

    computed = LeRobotDataset(data_config(physical_dir, stats_source="episodes"))
    assert computed.normalization["action"] == {"mode": "MIN_MAX", "stats": "computed from the 4 training episodes"}
    stats_file = physical_dir / "meta/stats.json"
    saved = stats_file.read_bytes() if stats_file.is_file() else None
    try:
        doc = json.loads(saved) if saved else {}
        doc["action"] = {"min": [290.0, -10.0, 5.0], "max": [310.0, 400.0, 5.0], "mean": [300.0, 200.0, 5.0],
                         "std": [1.0, 100.0, 0.0], "count": [96]}
        stats_file.write_text(json.dumps(doc))
        ds = LeRobotDataset(data_config(physical_dir))
        assert ds.statistics()["action"]["min"] == [290.0, -10.0, 5.0]
        assert ds.normalization["action"]["stats"] == "meta/stats.json"
        cfg = type("Cfg", (), {"data": type("D", (), {"benchmark": "lerobot"})()})()
        write_dataset_description(tmp_path, cfg, ds)
        assert json.loads((tmp_path / "dataset.json").read_text())["normalization"] == ds.normalization
    finally:
        if saved is None:
            stats_file.unlink()
        else:
            stats_file.write_bytes(saved)


def test_mdt_learns_physical_units_at_calvins_loss_scale_and_predicts_in_those_units(physical_dir: Path) -> None:
    ds = LeRobotDataset(data_config(physical_dir))
    sampler = PlayBatchSampler(ds, 16, 16, seed=0)
    torch.manual_seed(0)
    policy = build_policy("mdt", tiny_mdt())
    policy.set_normalization(ds.statistics())
    first = to_play_batch(sampler.batch(0))
    bare = copy.deepcopy(policy)  # the same weights without the action normaliser (the bug)
    bare._norm_actions = bare._unnorm_actions = lambda actions: actions
    scaled = copy.deepcopy(first)  # the same windows with the actions already in [-1, 1]
    for part in (scaled.vis, scaled.lang):
        part.actions = policy._norm_actions(part.actions)

    def loss_of(p, batch: PlayBatch) -> float:
        torch.manual_seed(7)
        with torch.no_grad():
            return float(p.compute_loss(batch)[0])

    calvin_scale, ours, raw = loss_of(bare, scaled), loss_of(policy, first), loss_of(bare, first)
    print(f"first-batch loss: in [-1, 1] {calvin_scale:.3f}, physical normalised {ours:.3f}, raw {raw:.1f}")
    assert 0.5 < ours / calvin_scale < 2.0 and raw > 100 * ours

    opt = torch.optim.Adam(policy.parameters(), lr=2e-3)
    policy.train()
    for step in range(40):
        loss, _ = policy.compute_loss(to_play_batch(sampler.batch(step)))
        opt.zero_grad()
        loss.backward()
        opt.step()
    policy.eval()
    t = ds.vis_start(np.arange(ds.len_vis))
    b = ds.sample_batch(t, np.random.default_rng(0))
    obs = Observation(torch.from_numpy(b[K.RGB_STATIC]), torch.from_numpy(b[K.RGB_GRIPPER]),
                      torch.from_numpy(b[K.ROBOT_OBS]))
    pred = policy.predict_actions(obs, Goal(lang=ds.instruction_at(t)),
                                  torch.randn(len(t), T, A, generator=torch.Generator().manual_seed(0))).numpy()
    mae = np.abs(pred - b[K.ACTIONS]).mean(axis=(0, 1))
    print(f"open-loop MAE per entry {mae.round(3).tolist()} (ranges {(HIGH - LOW).tolist()})")
    assert np.all(pred[..., 0] >= 300.0 - 1e-3) and np.all(pred[..., 0] <= 303.0 + 1e-3)  # its units
    assert mae[0] < 0.15 * 3.0 and mae[1] < 0.15 * 371.0 and mae[2] < 0.5
