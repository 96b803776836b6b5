"""Strict typed configs: clear errors naming the source, the key and the nearest valid key."""

import subprocess
import sys

import pytest

from platform.benchmarks import finalize
from platform.config import ConfigError, dump_yaml, from_resolved_dict, load_config
from platform.paths import PROJECT_ROOT

SMOKE = PROJECT_ROOT / "configs" / "playtable_smoke.yaml"


def _write(tmp_path, text: str):
    path = tmp_path / "exp.yaml"
    path.write_text(text)
    return path


def test_smoke_config_loads_with_preset_and_file_values():
    cfg = load_config(SMOKE)
    assert cfg.policy == "mdt" and cfg.model_preset == "smoke"
    assert cfg.env.image_size_static == 96
    assert cfg.train.betas == (0.9, 0.9)


def test_set_overrides_reach_nested_model_fields():
    cfg = load_config(SMOKE, ["model.mgf.mask_ratio=0.5", "train.max_steps=7", "model.cla.enabled=false"])
    assert cfg.model.mgf.mask_ratio == 0.5
    assert cfg.train.max_steps == 7
    assert cfg.model.cla.enabled is False


def test_resolved_config_round_trips_through_yaml():
    cfg = finalize(load_config(SMOKE, ["model.mgf.foresight=9"]))
    again = from_resolved_dict(__import__("yaml").safe_load(dump_yaml(cfg)))
    assert again == cfg


def test_finalize_derives_reader_chunk_and_foresight_from_the_model():
    cfg = finalize(load_config(SMOKE, ["model.mgf.foresight=9"]))
    assert cfg.data.calvin.foresight == 9
    assert cfg.data.calvin.action_chunk == cfg.model.action_chunk
    assert "playtable_" in cfg.data.calvin.path


def test_unknown_key_in_file_names_file_key_and_nearest(tmp_path):
    path = _write(tmp_path, "train:\n  max_step: 10\n")
    with pytest.raises(ConfigError) as err:
        load_config(path)
    msg = str(err.value)
    assert str(path) in msg and "'train.max_step'" in msg and "'train.max_steps'" in msg


def test_unknown_override_key_names_set_and_nearest():
    with pytest.raises(ConfigError) as err:
        load_config(SMOKE, ["model.mgf.mask_ratoi=0.5"])
    msg = str(err.value)
    assert "--set model.mgf.mask_ratoi" in msg and "'model.mgf.mask_ratio'" in msg


def test_wrong_type_names_key_expected_and_given_type():
    with pytest.raises(ConfigError) as err:
        load_config(SMOKE, ["train.max_steps=abc"])
    msg = str(err.value)
    assert "'train.max_steps'" in msg and "expects int" in msg and "'abc'" in msg


def test_bool_is_not_accepted_for_an_int_field():
    with pytest.raises(ConfigError, match="expects int"):
        load_config(SMOKE, ["eval.num_chains=true"])


def test_out_of_range_model_value_names_source_and_key():
    with pytest.raises(ConfigError) as err:
        load_config(SMOKE, ["model.mgf.mask_ratio=1.5"])
    msg = str(err.value)
    assert "--set model.mgf.mask_ratio" in msg and "'model.mgf.mask_ratio'" in msg and "1.5" in msg


def test_out_of_range_value_in_file_names_file_and_key(tmp_path):
    path = _write(tmp_path, "eval:\n  num_chains: 0\n")
    with pytest.raises(ConfigError) as err:
        load_config(path)
    msg = str(err.value)
    assert str(path) in msg and "'eval.num_chains'" in msg


def test_unknown_policy_and_preset_suggest_valid_names(tmp_path):
    with pytest.raises(ConfigError, match="did you mean 'mdt'"):
        load_config(_write(tmp_path, "policy: mdtt\n"))
    with pytest.raises(ConfigError, match="did you mean 'smoke'"):
        load_config(_write(tmp_path, "model_preset: smoky\n"))


def test_missing_file_and_bad_yaml_name_the_file(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "nope.yaml")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(_write(tmp_path, "train: [1, 2\n"))


def test_cli_reports_config_errors_without_a_traceback():
    out = subprocess.run(
        [sys.executable, "-m", "platform.train", str(SMOKE), "--set", "train.lr=5"],
        capture_output=True, text=True, cwd=PROJECT_ROOT, timeout=120,
    )
    assert out.returncode == 2
    assert "train.lr" in out.stderr and "Traceback" not in out.stderr
