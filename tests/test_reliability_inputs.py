"""Bad input is named, never trained on: every malformed input of issue 16 (items 5 and 6) as
a real file in the real format, each giving its family's error (dataset, checkpoint, config)
with a message naming the file and the key; config values that corrupt training; the cache
fingerprint seeing an edited frame; the restricted pickle; the checks before evaluation."""

from __future__ import annotations

import os
import pickle
import shutil
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from platform.benchmarks import check_eval, finalize
from platform.checkpoint import (
    CheckpointError,
    checkpoint_layers,
    load_policy,
    remove_stale_temp_dirs,
    write_checkpoint,
)
from platform.config import ConfigError, dump_yaml, load_config
from platform.config.calvin import CalvinDataConfig
from platform.data.calvin import CalvinDataset
from platform.data.errors import DatasetError, load_pickled_npy
from platform.data.windows import check_language
from platform.paths import PROJECT_ROOT
from tests.fixtures.calvin_official import write_official_calvin_split

SMALL = dict(image_size=24, gripper_size=12, tactile_size=(8, 6))
FRAME = 358490  # a frame of the fixture's first segment


@pytest.fixture(scope="module")
def split(tmp_path_factory) -> Path:
    return write_official_calvin_split(tmp_path_factory.mktemp("calvin"), validation=False, **SMALL)["root"]


def copy(split: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "copy"
    shutil.copytree(split, dst, ignore=shutil.ignore_patterns(".cache_*"))
    return dst


def frame(root: Path, fid: int = FRAME) -> Path:
    return root / "training" / f"episode_{fid:07d}.npz"


def rewrite(path: Path, **changes) -> None:
    with np.load(path) as f:
        data = {k: f[k] for k in f.files}
    data.update(changes)
    np.savez(path, **data)


def corrupt_member(path: Path, member: str) -> None:
    """Flip bytes inside one stored member's array data (its CRC no longer matches)."""
    with zipfile.ZipFile(path) as z:
        info = z.getinfo(member)
    raw = bytearray(path.read_bytes())
    name_len, extra_len = int.from_bytes(raw[info.header_offset + 26:info.header_offset + 28], "little"), \
        int.from_bytes(raw[info.header_offset + 28:info.header_offset + 30], "little")
    data = info.header_offset + 30 + name_len + extra_len
    for i in range(info.compress_size - 8, info.compress_size):  # the last array bytes
        raw[data + i] ^= 0xFF
    path.write_bytes(bytes(raw))


def open_split(root: Path, use_cache: bool = True, **kw) -> CalvinDataset:
    return CalvinDataset(CalvinDataConfig(path=str(root), use_cache=use_cache, **kw))


def read_all(root: Path) -> None:
    """Read every window of the naive (npz per frame) path."""
    ds = open_split(root, use_cache=False)
    ds.sample_batch(ds.vis_start(np.arange(ds.len_vis)), np.random.default_rng(0))


# ---- the table: (name, damage(root) -> None, action(root), error type, what the message names)
def _npz_truncated(root):
    f = frame(root)
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])


def _stats_nan(root):
    p = root / "training" / "statistics.yaml"
    p.write_text(p.read_text().replace("- 0.1\n", "- .nan\n", 1))


def _lang_no_annotations(root):
    np.save(root / "training" / "lang_annotations" / "auto_lang_ann.npy",
            {"language": {"ann": [], "task": [], "emb": np.zeros((0, 1, 384))},
             "info": {"episodes": [], "indx": []}}, allow_pickle=True)


def _lang_evil_pickle(root):
    class Evil:
        def __reduce__(self):
            return (os.system, ("echo pwned",))

    with open(root / "training" / "lang_annotations" / "auto_lang_ann.npy", "wb") as f:
        np.lib.format.write_array_header_1_0(f, {"descr": "|O", "fortran_order": False, "shape": ()})
        pickle.dump(Evil(), f, protocol=3)


CALVIN_CASES = [
    ("npz truncated", _npz_truncated, open_split, [f"episode_{FRAME:07d}.npz", "not a readable npz", "rel_actions"]),
    ("npz zero bytes", lambda r: frame(r).write_bytes(b""), open_split,
     [f"episode_{FRAME:07d}.npz", "not a readable npz", "rel_actions"]),
    ("npz member corrupted", lambda r: corrupt_member(frame(r), "rel_actions.npy"), open_split,
     [f"episode_{FRAME:07d}.npz", "'rel_actions'", "corrupted"]),
    ("ep_start_end_ids zero bytes", lambda r: (r / "training" / "ep_start_end_ids.npy").write_bytes(b""),
     open_split, ["ep_start_end_ids.npy", "[start, end]"]),
    ("auto_lang_ann zero bytes",
     lambda r: (r / "training" / "lang_annotations" / "auto_lang_ann.npy").write_bytes(b""),
     open_split, ["auto_lang_ann.npy", "language.ann"]),
    ("auto_lang_ann runs code", _lang_evil_pickle, open_split, ["auto_lang_ann.npy", "posix.system"]),
    ("scene_info zero bytes", lambda r: (r / "training" / "scene_info.npy").write_bytes(b""),
     open_split, ["scene_info.npy", "{scene: [first, last]}"]),
    ("image shape differs (no cache)",
     lambda r: rewrite(frame(r), rgb_static=np.zeros((20, 24, 3), np.uint8)), read_all,
     [f"episode_{FRAME:07d}.npz", "'rgb_static'", "(20, 24, 3)"]),
    ("image shape differs (cache)",
     lambda r: rewrite(frame(r), rgb_static=np.zeros((20, 24, 3), np.uint8)), open_split,
     [f"episode_{FRAME:07d}.npz", "'rgb_static'", "(20, 24, 3)"]),
    ("NaN actions (cache)", lambda r: rewrite(frame(r), rel_actions=np.full(7, np.nan)), open_split,
     [f"episode_{FRAME:07d}.npz", "'rel_actions'", "non-finite"]),
    ("inf proprio (no cache)", lambda r: rewrite(frame(r), robot_obs=np.full(15, np.inf)), read_all,
     [f"episode_{FRAME:07d}.npz", "'robot_obs'", "non-finite"]),
    ("NaN statistics", _stats_nan, open_split, ["statistics.yaml", "'robot_obs.std'"]),
    ("no language annotations", _lang_no_annotations,
     lambda r: check_language(open_split(r, lang_required=False), batch_lang=2),
     ["auto_lang_ann.npy", "'language.ann'", "train.batch_lang=2"]),
]


@pytest.mark.parametrize("name,damage,action,names", CALVIN_CASES, ids=[c[0] for c in CALVIN_CASES])
def test_each_malformed_calvin_file_is_a_dataset_error_naming_file_and_key(split, tmp_path, name, damage,
                                                                          action, names):
    root = copy(split, tmp_path)
    damage(root)
    with pytest.raises(DatasetError) as err:
        action(root)
    for text in names:
        assert text in str(err.value), (name, str(err.value))


def test_language_dropped_on_purpose_is_a_warning_naming_the_file(split, tmp_path):
    root = copy(split, tmp_path)
    _lang_no_annotations(root)
    with pytest.warns(UserWarning, match=r"auto_lang_ann\.npy.*train\.batch_lang=0"):
        check_language(open_split(root, lang_required=False), batch_lang=0)


def test_a_libero_task_whose_labelled_demo_is_too_short_names_file_and_demo(tmp_path):
    from platform.config.libero import LiberoDataConfig
    from platform.data.libero import LiberoDataset
    from tests.test_libero_data import write_official_file

    write_official_file(tmp_path / "soup_demo.hdf5", "alphabet_soup", 1, lengths=[6])
    write_official_file(tmp_path / "cheese_demo.hdf5", "cream_cheese", 2, lengths=[20, 20])
    ds = LiberoDataset(LiberoDataConfig(path=str(tmp_path), action_chunk=10, lang_fraction=0.02))
    with pytest.raises(DatasetError) as err:
        check_language(ds, batch_lang=4)
    for text in ("soup_demo.hdf5", "data/demo_0", "task 'soup'", "action_chunk=10"):
        assert text in str(err.value)


def test_libero_label_split_is_keyed_by_the_task_name_not_the_file_order(tmp_path):
    from platform.config.libero import LiberoDataConfig
    from platform.data.libero import LiberoDataset
    from tests.test_libero_data import write_official_file

    write_official_file(tmp_path / "soup_demo.hdf5", "alphabet_soup", 20, lengths=[12] * 20)
    cfg = LiberoDataConfig(path=str(tmp_path), action_chunk=4, lang_fraction=0.1, use_cache=False)
    before = LiberoDataset(cfg)
    labelled = [n for n, lab in zip(before.demo_name, before.demo_labelled, strict=True) if lab]
    write_official_file(tmp_path / "aaa_first_demo.hdf5", "butter", 20, lengths=[12] * 20)  # sorts first
    after = LiberoDataset(cfg)
    assert after.files[0].name == "aaa_first_demo.hdf5"
    assert [n for n, lab in zip(after.demo_name, after.demo_labelled, strict=True)
            if lab and n.startswith("soup")] == labelled


# ---- checkpoints ---------------------------------------------------------------------------
def _small_cfg(*extra: str):
    return finalize(load_config("configs/playtable_smoke.yaml", [
        "model.image_size_static=32", "model.image_size_gripper=32", "model.mgf.image_size=32",
        "model.mgf.patch_size=8", *extra]))


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory) -> Path:
    from models.registry import build_policy

    cfg = _small_cfg()
    torch.manual_seed(0)
    state = build_policy(cfg.policy, cfg.model).state_dict()
    root = tmp_path_factory.mktemp("ckpt") / "checkpoints"
    return write_checkpoint(root, 5, {"ema": state, "weights": state, "policy": "mdt"}, dump_yaml(cfg), {})


def _other_policy_state(policy: str) -> dict:
    from models.registry import build_policy

    cfg = _small_cfg(f"policy={policy}")
    return build_policy(cfg.policy, cfg.model).state_dict()


def _copy_ckpt(ckpt: Path, tmp_path: Path) -> Path:
    dst = tmp_path / ckpt.name
    shutil.copytree(ckpt, dst)
    return dst


def test_truncated_policy_pt_is_a_checkpoint_error_naming_the_file(ckpt, tmp_path):
    c = _copy_ckpt(ckpt, tmp_path)
    (c / "policy.pt").write_bytes((c / "policy.pt").read_bytes()[:5000])
    with pytest.raises(CheckpointError, match=r"policy\.pt: not a readable checkpoint"):
        load_policy(c)


@pytest.mark.parametrize("with_name", [True, False], ids=["named", "legacy"])
def test_weights_of_another_policy_say_so(ckpt, tmp_path, with_name):
    c = _copy_ckpt(ckpt, tmp_path)
    other = _other_policy_state("mt_act")
    torch.save({"ema": other, "weights": other, **({"policy": "mt_act"} if with_name else {})}, c / "policy.pt")
    with pytest.raises(CheckpointError) as err:
        load_policy(c)
    msg = str(err.value)
    assert "policy.pt" in msg and "config.yaml" in msg
    if with_name:
        assert "key 'policy'" in msg and "'mt_act'" in msg and "'mdt'" in msg
    else:
        assert "weights of another policy or architecture" in msg and "missing keys" in msg


def test_changing_policy_of_a_checkpoint_names_policy_not_an_unrelated_key(ckpt):
    with pytest.raises(ConfigError) as err:
        checkpoint_layers(ckpt, ["policy=mt_act"])
    msg = str(err.value)
    assert msg.startswith("--set policy=mt_act") and "config.yaml" in msg and "'mdt'" in msg
    assert "model." not in msg
    checkpoint_layers(ckpt, ["policy=mdt", "eval.num_chains=2"])  # the same policy is fine


def test_stale_temp_dirs_of_killed_writes_go_and_step_dirs_get_the_umask(ckpt, tmp_path):
    root = tmp_path / "checkpoints"
    shutil.copytree(ckpt.parent, root)
    dead = subprocess.Popen(["true"])
    dead.wait()
    stale = root / f".tmp_step_0000010_{dead.pid}_0123abcd"  # a write whose process is gone
    (stale / "sub").mkdir(parents=True)
    (stale / "policy.pt").write_bytes(b"x" * 1000)
    legacy = root / ".tmp_step_0000005_k2j3h4g5"  # the old mkdtemp name: always from a finished run
    legacy.mkdir()
    live = root / f".tmp_step_0000011_{os.getppid()}_0123abcd"  # a live process's write
    live.mkdir()
    state = torch.load(ckpt / "policy.pt", weights_only=True)
    final = write_checkpoint(root, 6, state, (ckpt / "config.yaml").read_text(), {})
    assert not stale.exists() and not legacy.exists() and live.exists()
    umask = os.umask(0)
    os.umask(umask)
    assert final.stat().st_mode & 0o777 == 0o777 & ~umask
    assert remove_stale_temp_dirs(root) == []


# ---- config values -------------------------------------------------------------------------
@pytest.mark.parametrize("item,key", [
    ("train.grad_clip=-1", "train.grad_clip"), ("train.weight_decay=-5", "train.weight_decay"),
    ("train.grad_clip=.nan", "train.grad_clip"), ("train.final_lr_factor=2", "train.final_lr_factor"),
    ("train.ema_power=0", "train.ema_power"), ("train.num_threads=-2", "train.num_threads"),
    ("eval.worker_threads=0", "eval.worker_threads"), ("eval.worker_cpus=-1", "eval.worker_cpus"),
    ("eval.pipeline_groups=0", "eval.pipeline_groups"),
    ("tracking.connect_timeout_s=0", "tracking.connect_timeout_s"),
])
def test_values_that_corrupt_training_are_refused_naming_the_key(item, key):
    with pytest.raises(ConfigError) as err:
        load_config("configs/playtable_smoke.yaml", [item])
    assert f"--set {item.split('=')[0]}" in str(err.value) and f"'{key}'" in str(err.value)


def test_exponent_floats_are_numbers_on_the_command_line_and_in_files(tmp_path):
    assert load_config(None, ["train.lr=1e-4"]).train.lr == pytest.approx(1e-4)
    assert load_config(None, ["train.weight_decay=5E-3"]).train.weight_decay == pytest.approx(5e-3)
    path = tmp_path / "c.yaml"
    path.write_text("train:\n  lr: 3e-4\n  grad_clip: 1e0\n")
    cfg = load_config(path)
    assert cfg.train.lr == pytest.approx(3e-4) and cfg.train.grad_clip == 1.0
    assert load_config(None, ["name=run1e5"]).name == "run1e5"  # not a number: stays text


def test_an_empty_config_file_is_refused(tmp_path):
    for text in ("", "# only a comment\n"):
        path = tmp_path / "empty.yaml"
        path.write_text(text)
        with pytest.raises(ConfigError, match=r"empty\.yaml: the file is empty"):
            load_config(path)


# ---- the cache fingerprint -------------------------------------------------------------------
def test_an_edited_frame_invalidates_the_cache_and_nan_in_it_is_named(split, tmp_path):
    root = copy(split, tmp_path)
    ds = open_split(root)
    assert ds.sample(FRAME, np.random.default_rng(0))["actions"][0, 0] != 0.5
    time.sleep(0.01)  # a new mtime even on coarse clocks
    rewrite(frame(root), rel_actions=np.full(7, 0.5))
    again = open_split(root)  # same names, same counts: the old fingerprint matched this
    assert again.sample(FRAME, np.random.default_rng(0))["actions"][0, 0] == 0.5
    rewrite(frame(root), rel_actions=np.r_[np.zeros(6), np.nan])
    with pytest.raises(DatasetError, match=rf"episode_{FRAME:07d}\.npz: key 'rel_actions'.*non-finite"):
        open_split(root)


def test_pickles_load_only_from_calvins_pickled_files(tmp_path):
    np.save(tmp_path / "auto_lang_ann.npy", {"a": np.arange(3), "b": ["x"]}, allow_pickle=True)
    data = load_pickled_npy(tmp_path / "auto_lang_ann.npy", "a dict")
    assert list(data["a"]) == [0, 1, 2] and data["b"] == ["x"]
    np.save(tmp_path / "other.npy", {"a": 1}, allow_pickle=True)
    with pytest.raises(DatasetError, match=r"other\.npy: refusing to unpickle"):
        load_pickled_npy(tmp_path / "other.npy", "a dict")
    allowed = [ln for p in PROJECT_ROOT.joinpath("platform").rglob("*.py")
               for ln in p.read_text().splitlines() if "load(" in ln and "allow_pickle=True" in ln]
    assert allowed == [], allowed  # the restricted unpickler is the one way in


# ---- checks before evaluation builds anything --------------------------------------------------
def test_a_missing_clip_path_is_reported_before_any_worker_is_built():
    from platform.evaluate import run_protocol

    cfg = _small_cfg("model.encoder.goal_encoder=clip")
    with pytest.raises(ConfigError, match=r"model\.encoder\.clip_vision_path='': empty.*goal_encoder"):
        run_protocol(object(), cfg, use_ray=False)  # object(): the runner is never built either
    cfg = _small_cfg("model.encoder.lang_encoder=clip", "model.encoder.clip_text_path=/no/such/dir")
    with pytest.raises(ConfigError, match=r"clip_text_path='/no/such/dir': no such directory"):
        check_eval(cfg)


def test_a_calvin_env_copy_without_git_is_named_before_hydra_runs(tmp_path, monkeypatch):
    checkout = tmp_path / "calvin_env"  # the layout of a checkout: conf/ and the package
    (checkout / "conf").mkdir(parents=True)
    (checkout / "conf" / "config_data_collection.yaml").write_text("defaults: []\n")
    (checkout / "calvin_env").mkdir()
    (checkout / "calvin_env" / "__init__.py").write_text("")
    monkeypatch.syspath_prepend(str(checkout))
    monkeypatch.delitem(sys.modules, "calvin_env", raising=False)
    cfg = _small_cfg("eval.benchmark=calvin_env", f"eval.calvin_env.root={checkout}")
    with pytest.raises(ConfigError, match=r"not a git checkout \(no \.git"):
        check_eval(cfg)
    subprocess.run(["git", "init", "-q", str(checkout)], check=True, timeout=60)
    check_eval(cfg)  # a real checkout passes


def test_atomic_writes_leave_no_temp_file_and_the_mode_open_would_give(tmp_path):
    from platform.files import atomic_write_text

    target = tmp_path / "out" / "results.md"
    atomic_write_text(target, "one")
    atomic_write_text(target, "two")
    umask = os.umask(0)
    os.umask(umask)
    assert target.read_text() == "two" and [p.name for p in target.parent.iterdir()] == ["results.md"]
    assert target.stat().st_mode & 0o777 == 0o666 & ~umask  # not mkstemp's 0600


# ---- issue 24 (items 3 and 4): constant columns, empty annotation files, short labelled demos
def _write_collection(split_dir: Path, constant: float) -> None:
    """Two 15-frame episodes by the project's writer; robot_obs column 6 never moves."""
    from platform.data.calvin_writer import CalvinSplitWriter, write_split_metadata

    rng = np.random.default_rng(0)
    w = CalvinSplitWriter(split_dir)
    for _ in range(2):
        for _ in range(15):
            robot = rng.normal(size=15).astype(np.float32)
            robot[6] = constant
            w.add_frame({"rgb_static": rng.integers(0, 255, (8, 8, 3), dtype=np.uint8),
                         "rgb_gripper": rng.integers(0, 255, (4, 4, 3), dtype=np.uint8),
                         "actions": rng.normal(size=7), "rel_actions": rng.normal(size=7),
                         "robot_obs": robot, "scene_obs": rng.normal(size=24)})
        w.end_episode()
    write_split_metadata(split_dir, w.segments, [(0, 12, "open_drawer", "open the drawer")])


@pytest.mark.parametrize("use_cache", [True, False], ids=["cache", "npz"])
def test_a_constant_robot_obs_column_the_writer_writes_is_read_back_and_normalises_finite(
        tmp_path, use_cache):
    import yaml

    _write_collection(tmp_path / "training", constant=0.3)
    written = yaml.safe_load((tmp_path / "training" / "statistics.yaml").read_text())["robot_obs"][0]
    assert written["std"][6] == 1.0  # centred only: an off-by-0.01 value stays off by 0.01
    assert all(0.3 < s < 3.0 for i, s in enumerate(written["std"]) if i != 6)  # the others: their own
    ds = open_split(tmp_path, use_cache=use_cache)
    stats = ds.statistics()["robot_obs"]
    obs = ds.sample_batch(ds.vis_start(np.arange(ds.len_vis)), np.random.default_rng(0))["robot_obs"]
    normed = (obs - np.asarray(stats["mean"])) / np.asarray(stats["std"])
    assert np.isfinite(normed).all() and np.abs(normed[:, 6]).max() < 1e-6
    assert abs((0.31 - stats["mean"][6]) / stats["std"][6]) < 0.02


def test_a_zero_std_in_a_statistics_file_is_read_as_an_unscaled_column(split, tmp_path):
    import yaml

    from platform.data.calvin import parse_statistics

    root = copy(split, tmp_path)
    path = root / "training" / "statistics.yaml"
    before = parse_statistics(path)
    data = yaml.safe_load(path.read_text())
    data["robot_obs"][0]["std"][3] = 0.0  # what this project's writer wrote before issue 24
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    after = open_split(root).statistics()["robot_obs"]
    assert after["std"][3] == 1.0
    assert after["std"][:3] + after["std"][4:] == before["robot_obs"]["std"][:3] + before["robot_obs"]["std"][4:]


@pytest.mark.parametrize("key,value", [("robot_obs", -0.5), ("robot_obs", float("nan")),
                                       ("scene_obs", -0.5), ("scene_obs", float("inf"))])
def test_a_negative_or_non_finite_std_is_refused_naming_the_file_and_key(split, tmp_path, key, value):
    import yaml

    root = copy(split, tmp_path)
    path = root / "training" / "statistics.yaml"
    data = yaml.safe_load(path.read_text())
    data[key][0]["std"][2] = value
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    with pytest.raises(DatasetError) as err:
        open_split(root)
    assert str(path) in str(err.value) and f"'{key}.std'" in str(err.value) and ">= 0" in str(err.value)


@pytest.mark.parametrize("use_cache", [True, False], ids=["cache", "npz"])
def test_an_annotation_file_without_annotations_is_refused_while_language_is_required(
        split, tmp_path, use_cache):
    root = copy(split, tmp_path)
    _lang_no_annotations(root)
    with pytest.raises(DatasetError) as err:
        open_split(root, use_cache=use_cache)
    msg = str(err.value)
    assert str(root / "training" / "lang_annotations" / "auto_lang_ann.npy") in msg
    assert "holds no annotations" in msg and "data.calvin.lang_required=false" in msg


@pytest.mark.parametrize("use_cache", [True, False], ids=["cache", "npz"])
def test_an_annotation_file_without_annotations_warns_naming_it_when_language_is_optional(
        split, tmp_path, use_cache):
    root = copy(split, tmp_path)
    _lang_no_annotations(root)
    with pytest.warns(UserWarning, match=r"lang_annotations/auto_lang_ann\.npy: holds no annotations"):
        ds = open_split(root, use_cache=use_cache, lang_required=False)
    assert ds.len_lang == 0 and ds.len_vis > 0


def test_a_libero_task_whose_labelled_demos_are_shorter_than_the_window_warns_once_per_task(tmp_path):
    import warnings

    from platform.config.libero import LiberoDataConfig
    from platform.data.libero import LiberoDataset
    from tests.test_libero_data import write_official_file

    write_official_file(tmp_path / "soup_demo.hdf5", "alphabet_soup", 1, lengths=[6])
    write_official_file(tmp_path / "butter_demo.hdf5", "butter", 3, lengths=[5, 7, 8])
    write_official_file(tmp_path / "cheese_demo.hdf5", "cream_cheese", 2, lengths=[20, 20])
    cfg = LiberoDataConfig(path=str(tmp_path), action_chunk=10, lang_fraction=0.5)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ds = LiberoDataset(cfg)
    said = [str(w.message) for w in caught if "has no language window" in str(w.message)]
    assert len(said) == 2, said  # soup and butter, each once; cheese has its window
    soup = next(m for m in said if "task 'soup'" in m)
    assert str(tmp_path / "soup_demo.hdf5") in soup and "data/demo_0 (6 frames)" in soup
    assert "action_chunk=10" in soup
    butter = next(m for m in said if "task 'butter'" in m)
    assert butter.count("data/demo_") == 2 and "frames)" in butter  # both labelled demos, one warning
    assert ds.len_lang == 1 and ds.lang_text[0].startswith("pick up the cream cheese")
