"""Sequential evaluation in the sweep: chain ranges that equal a full run's chains, the sweep
file's `sequential` section, and the round loop that evaluates the settings that go on."""

from __future__ import annotations

import pytest

from platform.config import load_config

TINY_EVAL = ["env.image_size_static=32", "env.image_size_gripper=32", "model.image_size_static=32",
             "model.image_size_gripper=32", "model.mgf.image_size=32", "model.mgf.patch_size=8",
             "eval.max_steps_per_task=12", "eval.record_chains=0"]


def _evaluate_range(first: int, num: int, workers: int) -> list[dict]:
    """The per-chain details of chains [first, first + num) of an untrained tiny MDT policy."""
    import torch

    from models.registry import build_policy
    from platform.benchmarks import finalize
    from platform.evaluate import evaluate_policy

    cfg = finalize(load_config("configs/playtable_smoke.yaml", TINY_EVAL + [
        f"eval.first_chain={first}", f"eval.num_chains={num}", f"eval.num_workers={workers}"]))
    torch.manual_seed(0)  # the same untrained weights for every call
    return evaluate_policy(build_policy(cfg.policy, cfg.model), cfg, use_ray=False)["details"]


@pytest.mark.parametrize("workers", [1, 2])
def test_chains_evaluated_in_two_rounds_on_any_workers_are_those_of_one_full_evaluation(workers,
                                                                                      torch_one_thread):
    full = _evaluate_range(0, 4, 1)
    rounds = _evaluate_range(0, 2, workers) + _evaluate_range(2, 2, workers)
    assert [d["chain"] for d in rounds] == [0, 1, 2, 3]
    assert rounds == full  # tasks, outcomes, step counts and the final robot state of every chain


def test_a_negative_first_chain_is_refused_naming_the_key():
    with pytest.raises(Exception, match="first_chain must be >= 0"):
        load_config("configs/playtable_smoke.yaml", ["eval.first_chain=-1"])


def _spec_file(tmp_path, **extra) -> str:
    import yaml

    path = tmp_path / "seq.yaml"
    path.write_text(yaml.safe_dump({"name": "seq", "base": "configs/playtable_smoke.yaml",
                                    "params": {"model.mgf.mask_ratio": {"grid": [0.5, 1.0]}}, **extra}))
    return str(path)


def test_a_sequential_section_makes_each_trial_evaluate_the_first_round(tmp_path):
    from platform.config import config_layers, from_yaml
    from platform.sweep.spec import load_sweep
    from platform.sweep.trials import plan_trials, trial_key

    path = _spec_file(tmp_path, sequential={"round_chains": 10, "max_chains": 30},
                      search={"algorithm": "grid", "seeds": [0, 1]})
    spec = load_sweep(path)
    assert (spec.sequential.enabled, spec.sequential.round_chains, spec.sequential.max_chains) == (True, 10, 30)
    plans = plan_trials(spec, config_layers(spec.base), path)
    assert {from_yaml(p.config_yaml).eval.num_chains for p in plans} == {10}
    # one seed: no comparison can stop before the cap, so each trial evaluates all of it
    one = load_sweep(_spec_file(tmp_path, sequential={"round_chains": 10, "max_chains": 30}))
    one_plans = plan_trials(one, config_layers(one.base), path)
    assert {from_yaml(p.config_yaml).eval.num_chains for p in one_plans} == {30}
    assert {p.key for p in one_plans} == {trial_key(p.params, p.seed) for p in plans if p.seed == 0}
    off = load_sweep(_spec_file(tmp_path, sequential=False))
    assert not off.sequential.enabled
    assert {from_yaml(p.config_yaml).eval.num_chains for p in plan_trials(off, config_layers(off.base), path)} == {50}


@pytest.mark.parametrize(("section", "message"), [
    (True, "key 'sequential' expects false or a mapping"),
    ({"round_chains": 10}, "sequential.max_chains is missing"),
    ({"round_chains": 0, "max_chains": 5}, "sequential.round_chains must be >= 1"),
    ({"round_chains": 10, "max_chains": 5}, r"sequential.max_chains \(5\) must be >= sequential.round_chains"),
    ({"round_chains": 2, "max_chains": 4, "rounds": 3}, "unknown key 'sequential.rounds'"),
])
def test_a_bad_sequential_section_is_refused_naming_the_file_and_key(tmp_path, section, message):
    from platform.config import ConfigError
    from platform.sweep.spec import load_sweep

    with pytest.raises(ConfigError, match=message) as err:
        load_sweep(_spec_file(tmp_path, sequential=section))
    assert "seq.yaml" in str(err.value)


def test_sequential_evaluation_with_an_optuna_search_is_refused(tmp_path):
    from platform.config import ConfigError
    from platform.sweep.spec import load_sweep

    with pytest.raises(ConfigError, match="sequential evaluation needs search.algorithm grid"):
        load_sweep(_spec_file(tmp_path, sequential={"round_chains": 2, "max_chains": 4},
                              search={"algorithm": "optuna"},
                              params={"model.mgf.weight": {"loguniform": [0.01, 1.0]}}))


# synthetic chain outcomes per (setting, seed): a seed offset plus chain noise, as measured
MEANS = {0.75: (1.0, 0.02), 1.0: (4.0, 0.02), 0.5: (1.5, 0.05)}


def _outcomes(mask: float, seed: int, first: int, end: int) -> list[float]:
    import numpy as np

    mean, tau = MEANS[mask]
    offset = tau * np.random.default_rng([seed, 99]).standard_normal()
    return [float(mean + offset + 1.3 * np.random.default_rng([int(mask * 100), seed, i]).standard_normal())
            for i in range(first, end)]


def _rows(seeds: int = 3) -> list[dict]:
    """What the driver reads back after Tune's phase: each trial's first round of 10 chains."""
    return [{"key": f"mask={m},seed={s}", "params": {"model.mgf.mask_ratio": m}, "seed": s, "metrics": {},
             "units": {"eval/avg_len": _outcomes(m, s, 0, 10)}} for m in MEANS for s in range(seeds)]


def test_the_round_loop_stops_each_setting_where_the_plan_says_and_a_rerun_reuses_every_round(tmp_path):
    from platform.sweep.driver import round_path, run_rounds
    from platform.sweep.spec import SequentialSpec

    calls = []

    def evaluate(key: str, first: int, end: int) -> dict:
        row = next(r for r in _rows() if r["key"] == key)
        calls.append((key, first, end))
        return {"first": first, "end": end, "metrics": {}, "details": [],
                "units": {"eval/avg_len": _outcomes(row["params"]["model.mgf.mask_ratio"], row["seed"], first, end)}}

    seq = SequentialSpec(True, 10, 50)
    args = (["model.mgf.mask_ratio"], "eval/avg_len", "max", {"model.mgf.mask_ratio": 0.75}, seq, tmp_path)
    rows = _rows()
    plan = run_rounds(rows, *args, evaluate)
    stopped = {k: (s.reason, s.chains) for k, s in plan.settings.items()}
    assert plan.next_chains is None and stopped["mask_ratio=1"][0] == "decided: better"
    assert any(chains < 50 for _, chains in stopped.values()) and calls
    for row in rows:
        n = stopped[f"mask_ratio={row['params']['model.mgf.mask_ratio']:g}"][1]
        # each seed has exactly the chains of its setting's stopping point, in chain order
        assert row["units"]["eval/avg_len"] == _outcomes(row["params"]["model.mgf.mask_ratio"], row["seed"], 0, n)
        assert sorted(p.name for p in round_path(tmp_path, row["key"], 0, 1).parent.glob("*.json")) == \
            sorted(f"{a}-{a + 9}.json" for a in range(10, n, 10))

    def refuse(key: str, first: int, end: int) -> dict:
        raise AssertionError(f"{key}: chains {first}-{end - 1} were stored and evaluated again")

    again = _rows()
    replay = run_rounds(again, *args, refuse)
    assert {k: (s.reason, s.chains) for k, s in replay.settings.items()} == stopped  # the same stopping point
    assert [r["units"] for r in again] == [r["units"] for r in rows]


def test_rounds_stored_by_a_one_seed_run_count_only_up_to_the_stopping_point_once_seeds_are_added(tmp_path):
    from platform.sweep.driver import run_rounds
    from platform.sweep.spec import SequentialSpec

    def evaluate(key: str, first: int, end: int) -> dict:
        row = next(r for r in _rows() if r["key"] == key)
        return {"first": first, "end": end, "metrics": {}, "details": [],
                "units": {"eval/avg_len": _outcomes(row["params"]["model.mgf.mask_ratio"], row["seed"], first, end)}}

    args = (["model.mgf.mask_ratio"], "eval/avg_len", "max", {"model.mgf.mask_ratio": 0.75},
            SequentialSpec(True, 10, 50), tmp_path)
    one = run_rounds(_rows(seeds=1), *args, evaluate)
    assert {s.reason for k, s in one.settings.items() if k != "mask_ratio=0.75"} == {"cap: 1 seed"}
    rows = _rows(seeds=3)  # seed 0 has 50 chains stored now
    plan = run_rounds(rows, *args, evaluate)
    assert plan.settings["mask_ratio=1"].chains < 50
    for row in rows:
        label = f"mask_ratio={row['params']['model.mgf.mask_ratio']:g}"
        assert len(row["units"]["eval/avg_len"]) == plan.settings[label].chains


@pytest.mark.parametrize(("base", "message"), [
    ("configs/libero_smoke_90.yaml", "benchmark 'libero' evaluates no chain range"),
    ("configs/calvin_d.yaml", "calvin_env evaluates 'official' ones"),
])
def test_sequential_evaluation_is_refused_where_a_later_round_cannot_continue_the_chains(tmp_path, base,
                                                                                        message):
    from platform.config import ConfigError, config_layers
    from platform.sweep.spec import load_sweep
    from platform.sweep.trials import plan_trials

    path = _spec_file(tmp_path, sequential={"round_chains": 2, "max_chains": 4}, base=base,
                      params={"train.lr": {"grid": [1e-3]}})
    spec = load_sweep(path)
    with pytest.raises(ConfigError, match=message) as err:
        plan_trials(spec, config_layers(base), path)
    assert "seq.yaml" in str(err.value)


def test_calvin_env_takes_sequential_evaluation_over_play_table_chains(tmp_path):
    from platform.config import config_layers
    from platform.sweep.spec import load_sweep
    from platform.sweep.trials import plan_trials

    path = _spec_file(tmp_path, sequential={"round_chains": 2, "max_chains": 4}, base="configs/calvin_d.yaml",
                      params={"train.lr": {"grid": [1e-3]}})
    spec = load_sweep(path)
    assert len(plan_trials(spec, config_layers(spec.base, ["eval.sequences=playtable"]), path)) == 1


def test_an_unreadable_stored_round_is_evaluated_again_and_the_result_is_the_same(tmp_path, capsys):
    from platform.sweep.driver import round_path, run_rounds
    from platform.sweep.spec import SequentialSpec

    calls = []

    def evaluate(key: str, first: int, end: int) -> dict:
        row = next(r for r in _rows() if r["key"] == key)
        calls.append((key, first))
        return {"first": first, "end": end, "metrics": {}, "details": [],
                "units": {"eval/avg_len": _outcomes(row["params"]["model.mgf.mask_ratio"], row["seed"], first, end)}}

    args = (["model.mgf.mask_ratio"], "eval/avg_len", "max", {"model.mgf.mask_ratio": 0.75},
            SequentialSpec(True, 10, 50), tmp_path)
    rows = _rows()
    run_rounds(rows, *args, evaluate)
    broken = round_path(tmp_path, rows[0]["key"], 10, 20)
    broken.write_text(broken.read_text()[:50])  # a truncated copy
    calls.clear()
    again = _rows()
    run_rounds(again, *args, evaluate)
    assert calls == [(rows[0]["key"], 10)] and "not a readable round" in capsys.readouterr().out
    assert [r["units"] for r in again] == [r["units"] for r in rows]
