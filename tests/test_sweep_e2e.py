"""The whole vertical slice at toy scale: collect -> Tune trials -> eval actors -> MLflow -> table."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from platform.paths import PROJECT_ROOT
from platform.sweep.cli import main as sweep_main
from platform.sweep.spec import load_sweep
from platform.video import resolve_format

pytestmark = pytest.mark.slow

TINY = [
    "env.image_size_static=32", "env.image_size_gripper=32",
    "model.image_size_static=32", "model.image_size_gripper=32", "model.mgf.image_size=32",
    "model.mgf.patch_size=8", "model.aug_shift_static=2", "model.aug_shift_gripper=2",
    "data.collect.frames_train=300", "data.collect.lang_fraction=0.05",
    "train.max_steps=6", "train.batch_vis=4", "train.batch_lang=2", "train.log_every=3",
    "train.checkpoint_every=3", "eval.num_chains=2", "eval.max_steps_per_task=20",
]


def _sweep_file(tmp_path, **extra):
    spec = {
        "name": "tiny_mask",
        "base": "configs/playtable_smoke.yaml",
        "metric": {"name": "eval/avg_len", "mode": "max"},
        "search": {"algorithm": "grid", "seeds": [0]},
        "params": {"model.mgf.mask_ratio": {"grid": [0.5, 1.0]}},
        **extra,
    }
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(spec))
    return path


def _args(tmp_path, uri, **extra):
    sets = TINY + [f"data.root={tmp_path / 'data'}", f"output_dir={tmp_path / 'runs'}", f"tracking.uri={uri}"]
    return [str(_sweep_file(tmp_path, **extra))] + [a for s in sets for a in ("--set", s)]


def test_dry_run_lists_every_trial_without_running(tmp_path):
    out = subprocess.run([sys.executable, "-m", "platform.sweep", "sweeps/mgf_mask.yaml", "--dry-run"],
                         capture_output=True, text=True, cwd=PROJECT_ROOT, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "3 trials" in out.stdout and "mask_ratio=0.75" in out.stdout


def test_every_shipped_sweep_file_validates_against_its_base_config():
    from platform.config import config_layers
    from platform.sweep.trials import plan_trials

    for path in sorted((PROJECT_ROOT / "sweeps").glob("*.yaml")):
        spec = load_sweep(path)
        assert spec.params, path
        plans = plan_trials(spec, config_layers(spec.base), str(path))
        assert spec.search.algorithm == "optuna" or len(plans) >= 3, path


def test_sweep_file_with_unknown_param_key_stops_before_running(tmp_path, capsys):
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump({"name": "bad", "base": "configs/playtable_smoke.yaml",
                                    "params": {"model.mgf.mask_rate": {"grid": [0.5]}}}))
    assert sweep_main([str(path), "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert "params.model.mgf.mask_rate" in err and "model.mgf.mask_ratio" in err


def test_an_unfinished_sweep_exits_1_and_publishes_nothing(tmp_path, monkeypatch, capsys):
    import platform.sweep.cli as cli

    def partial(*args, **kwargs) -> dict:  # what run_sweep returns after Ctrl-C with 1 of 3 done
        return {"text": "| setting |", "wall_s": 5.0, "trials_ok": 1, "trials_expected": 3}

    monkeypatch.setattr(cli, "run_sweep", partial)
    dest = tmp_path / "published.md"
    assert sweep_main(["sweeps/mgf_mask.yaml", "--out", str(tmp_path / "s"), "--publish", str(dest)]) == 1
    assert not dest.exists() and "1 of 3 trials finished" in capsys.readouterr().err


def test_sweep_runs_trials_tracks_them_and_resumes(tmp_path, mlflow_uri, ray_local, capsys):
    from mlflow.tracking import MlflowClient

    args = _args(tmp_path, mlflow_uri)
    assert sweep_main(args) == 0
    (sweep_dir,) = (tmp_path / "runs" / "sweeps" / "tiny_mask").glob("playtable_smoke_*")
    results = json.loads((sweep_dir / "results.json").read_text())
    assert len(results["rows"]) == 2
    assert {r["params"]["model.mgf.mask_ratio"] for r in results["rows"]} == {0.5, 1.0}
    assert "eval/avg_len" in results["rows"][0]["metrics"]
    table = (sweep_dir / "results.md").read_text().split("Per-task")[0]
    # n = seeds x chains, 95 % intervals, and each setting against the reference (the first)
    assert "| mask_ratio=0.5 | 2 (1 x 2) |" in table and "| mask_ratio=1 | 2 (1 x 2) |" in table
    # one seed per setting: the row compares the two trained policies, never "better"/"worse"
    assert "reference" in table and "| 1 seed: compares these two trained policies, not the settings |" in table
    rows = {r["label"]: r for r in results["table"]["settings"]}
    assert rows["mask_ratio=0.5"]["reference"] and rows["mask_ratio=1"]["comparison"]["verdict"]
    assert all(len(r["units"]["eval/avg_len"]) == 2 for r in results["rows"])
    assert (sweep_dir / "tiny_mask_eval_avg_len.png").stat().st_size > 1000

    client = MlflowClient(mlflow_uri)
    exp = client.get_experiment_by_name("mdt")
    parent_id = (sweep_dir / "mlflow_parent_run_id").read_text().strip()
    parent = client.get_run(parent_id)
    assert parent.info.status == "FINISHED"
    assert {a.path for a in client.list_artifacts(parent_id)} >= {"results.md", "sweep.yaml", "config.yaml"}
    children = client.search_runs([exp.experiment_id], f"tags.mlflow.parentRunId = '{parent_id}'")
    assert len(children) == 2
    for child in children:
        assert child.info.status == "FINISHED"
        assert child.data.params["model.mgf.mask_ratio"] in ("0.5", "1.0")
        assert "eval/avg_len" in child.data.metrics and "train/loss" in child.data.metrics
        assert len(client.get_metric_history(child.info.run_id, "train/loss")) >= 2
        names = {a.path for a in client.list_artifacts(child.info.run_id)}
        assert {"config.yaml", "checkpoint", "videos"} <= names
        # eval.record_chains (default 2) of the trial's chains, as rollout videos of its child run
        videos = {Path(a.path).name for a in client.list_artifacts(child.info.run_id, "videos")}
        assert videos == {f"chain_00{i}.{resolve_format('auto')}" for i in range(2)}
        # resolved once, by the driver: MLflow's config.yaml and params are what the trial trained
        trained = (sweep_dir / "trials" / child.data.tags["sweep.key"] / "config.yaml").read_text()
        logged = Path(client.download_artifacts(child.info.run_id, "config.yaml", str(tmp_path))).read_text()
        assert logged == trained
        assert child.data.params["train.num_threads"] == str(yaml.safe_load(trained)["train"]["num_threads"]) == "1"

    # Re-running resumes: finished trials are not retrained, the parent run is reused.
    ckpts = sorted(sweep_dir.glob("trials/*/checkpoints/step_*/policy.pt"))
    mtimes = [p.stat().st_mtime for p in ckpts]
    assert sweep_main(args) == 0
    assert [p.stat().st_mtime for p in ckpts] == mtimes
    assert (sweep_dir / "mlflow_parent_run_id").read_text().strip() == parent_id

    # Sequential evaluation over the finished trials (round 1 = their 2 chains): one seed gives
    # no verdict, so both rows run to the cap, chains 2-3 evaluated from each trial's checkpoint
    capsys.readouterr()
    sequential = {"sequential": {"round_chains": 2, "max_chains": 4}}
    assert sweep_main(_args(tmp_path, mlflow_uri, **sequential)) == 0
    assert "[sweep] sequential: 8 of 8 chains run (saving 0 % against every seed to max_chains)" \
        in capsys.readouterr().out
    results = json.loads((sweep_dir / "results.json").read_text())
    for row in results["rows"]:
        assert (sweep_dir / "trials" / row["key"] / "rounds" / "2-3.json").is_file()
        assert len(row["units"]["eval/avg_len"]) == 4
        assert row["metrics"]["eval/avg_len"] == pytest.approx(sum(row["units"]["eval/avg_len"]) / 4)
    table = (sweep_dir / "results.md").read_text().split("Per-task")[0]
    assert "| mask_ratio=0.5 | 4 (1 x 4) | cap at 4 |" in table
    assert "| mask_ratio=1 | 4 (1 x 4) | cap: 1 seed at 4 |" in table
    assert client.get_run(parent_id).data.metrics["sweep/chains_run"] == 8
    for child in client.search_runs([exp.experiment_id], f"tags.mlflow.parentRunId = '{parent_id}'"):
        assert child.data.metrics["eval/num_chains"] == 4
        assert child.data.tags["sweep.stopped"] in ("cap", "cap: 1 seed")

    # A second seed: seed 1 trains and evaluates its rounds; every trial counts the chains
    # of its setting's stopping point (seed 0's stored chains 2-3 too, or not)
    capsys.readouterr()
    assert sweep_main(_args(tmp_path, mlflow_uri, **sequential) + ["--seeds", "0,1"]) == 0
    out = capsys.readouterr().out
    results = json.loads((sweep_dir / "results.json").read_text())
    entries = {e["label"]: e for e in results["table"]["settings"]}
    assert len(results["rows"]) == 4 and all(len(e["seeds"]) == 2 for e in entries.values())
    run = 0
    for row in results["rows"]:
        entry = entries[f"mask_ratio={row['params']['model.mgf.mask_ratio']:g}"]
        assert len(row["units"]["eval/avg_len"]) == entry["chains"] in (2, 4)
        assert (sweep_dir / "trials" / row["key"] / "rounds" / "2-3.json").is_file() == \
            (row["seed"] == 0 or entry["chains"] == 4)
        run += entry["chains"]
        assert f"| {entry['label']} | {2 * entry['chains']} (2 x {entry['chains']}) | {entry['stopped']}" in \
            (sweep_dir / "results.md").read_text()
    assert f"[sweep] sequential: {run} of 16 chains run (saving {100 * (1 - run / 16):.0f} % against" in out


def test_the_same_file_format_drives_an_optuna_search(tmp_path, mlflow_uri, ray_local):
    path = tmp_path / "opt.yaml"
    path.write_text(yaml.safe_dump({
        "name": "tiny_optuna", "base": "configs/playtable_smoke.yaml",
        "metric": {"name": "eval/avg_len", "mode": "max"},
        "search": {"algorithm": "optuna", "num_samples": 2, "seeds": [0], "sampler_seed": 1},
        "params": {"model.mgf.weight": {"loguniform": [0.01, 1.0]}, "model.cla.enabled": {"choice": [True, False]}},
    }))
    sets = TINY + [f"data.root={tmp_path / 'data'}", f"output_dir={tmp_path / 'runs'}", f"tracking.uri={mlflow_uri}"]
    assert sweep_main([str(path)] + [a for s in sets for a in ("--set", s)]) == 0
    (sweep_dir,) = (tmp_path / "runs" / "sweeps" / "tiny_optuna").glob("playtable_smoke_*")
    rows = json.loads((sweep_dir / "results.json").read_text())["rows"]
    assert len(rows) == 2
    for row in rows:
        assert 0.01 <= row["params"]["model.mgf.weight"] <= 1.0
        assert row["params"]["model.cla.enabled"] in (True, False)
        assert "eval/avg_len" in row["metrics"]
