"""The MLflow dashboard as a study review: dataset inputs, system metrics, the sweep parent's
table and chart, the champion in the Model Registry, and the real UI showing all of it."""

import json
import shutil
import subprocess
import time
from pathlib import Path

import pytest
import torch
import yaml

from platform.sweep.spec import setting_label, short_names
from tests.fixtures.mlflow_ui import chromium, mlflow_server

SHOTS = Path("/tmp/mlflow_ui_shots")  # where the UI test leaves its screenshots
TINY = [
    "env.image_size_static=32", "env.image_size_gripper=32",
    "model.image_size_static=32", "model.image_size_gripper=32", "model.mgf.image_size=32",
    "model.mgf.patch_size=8", "model.aug_shift_static=2", "model.aug_shift_gripper=2",
    "data.collect.frames_train=300", "data.collect.lang_fraction=0.05",
    "train.max_steps=4", "train.batch_vis=4", "train.batch_lang=2", "train.log_every=2",
    "train.checkpoint_every=2", "eval.num_chains=2", "eval.max_steps_per_task=10",
]
SWEEP = {
    "name": "dash_tiny",
    "base": "configs/playtable_smoke.yaml",
    "metric": {"name": "eval/avg_len", "mode": "max"},
    "search": {"algorithm": "grid", "seeds": [0]},
    "params": {"model.cla.enabled": {"grid": [True, False]}},
}


def test_setting_names_use_the_shortest_unambiguous_key_suffix():
    keys = ["model.cla.enabled", "model.mgf.enabled", "model.mgf.mask_ratio", "train.lr", "model.lr"]
    assert short_names(keys) == {"model.cla.enabled": "cla", "model.mgf.enabled": "mgf",
                                 "model.mgf.mask_ratio": "mask_ratio", "train.lr": "train.lr",
                                 "model.lr": "model.lr"}
    assert setting_label({"model.cla.enabled": False, "model.mgf.enabled": True}) == "cla=off,mgf=on"
    assert setting_label({"model.mgf.mask_ratio": 0.5}) == "mask_ratio=0.5"
    assert setting_label({}) == "base"


@pytest.fixture(scope="module")
def tiny_sweep(tmp_path_factory, _migrated_mlflow_db, ray_local):
    """A finished two-setting sweep (CLA on/off, one seed) tracked to its own SQLite store."""
    from platform.sweep.cli import main as sweep_main

    root = tmp_path_factory.mktemp("dash_sweep")
    shutil.copy(_migrated_mlflow_db, root / "mlflow.db")
    uri = f"sqlite:///{root / 'mlflow.db'}"
    path = root / "dash_tiny.yaml"
    path.write_text(yaml.safe_dump(SWEEP))
    sets = TINY + [f"data.root={root / 'data'}", f"output_dir={root / 'runs'}", f"tracking.uri={uri}"]
    t0 = time.time()
    assert sweep_main([str(path)] + [a for s in sets for a in ("--set", s)]) == 0
    print(f"[test] tiny sweep in {time.time() - t0:.0f}s", flush=True)
    (sweep_dir,) = (root / "runs" / "sweeps" / "dash_tiny").glob("playtable_smoke_*")
    return {"root": root, "uri": uri, "sweep_dir": sweep_dir, "sets": sets,
            "parent_id": (sweep_dir / "mlflow_parent_run_id").read_text().strip()}


def _children(client, parent_id):
    exp = client.get_experiment_by_name("mdt")
    return client.search_runs([exp.experiment_id], f"tags.mlflow.parentRunId = '{parent_id}'")


@pytest.mark.slow
def test_training_run_logs_its_dataset_input_and_system_metrics(tiny_sweep, tmp_path, monkeypatch,
                                                               torch_one_thread):
    from mlflow.tracking import MlflowClient

    from platform.train import main as train_main

    monkeypatch.setenv("MLFLOW_SYSTEM_METRICS_SAMPLING_INTERVAL", "0.5")
    sets = [s for s in tiny_sweep["sets"] if not s.startswith("output_dir=")]
    run_dir = tmp_path / "run"
    assert train_main(["configs/playtable_smoke.yaml", "--no-eval", "--run-dir", str(run_dir)]
                      + [a for s in sets for a in ("--set", s)]) == 0
    client = MlflowClient(tiny_sweep["uri"])
    run = client.get_run((run_dir / "mlflow_run_id").read_text().strip())
    (inp,) = run.inputs.dataset_inputs
    described = json.loads((run_dir / "dataset.json").read_text())
    assert inp.dataset.name == described["name"] and inp.dataset.name.startswith("playtable:")
    assert inp.dataset.digest == described["digest"]
    assert json.loads(inp.dataset.source)["uri"] == described["source"]
    profile = json.loads(inp.dataset.profile)
    assert profile["frames"] >= 300 and profile["windows"] > 0 and 0 < profile["label_fraction"] < 1
    assert {t.key: t.value for t in inp.tags}["mlflow.data.context"] == "training"
    system = [k for k in run.data.metrics if k.startswith("system/")]
    assert "system/cpu_utilization_percentage" in system and "system/system_memory_usage_megabytes" in system


@pytest.mark.slow
def test_sweep_parent_holds_the_table_and_one_chart_and_children_carry_the_setting(tiny_sweep):
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tiny_sweep["uri"])
    parent = client.get_run(tiny_sweep["parent_id"])
    artifacts = {a.path for a in client.list_artifacts(tiny_sweep["parent_id"])}
    assert {"results.md", "results.html", "results_table.json", "dash_tiny_eval_avg_len.png"} <= artifacts
    html = (tiny_sweep["sweep_dir"] / "results.html").read_text()
    assert "<table>" in html and "data:image/png;base64," in html and "cla=on" in html
    table = json.loads(Path(client.download_artifacts(tiny_sweep["parent_id"], "results_table.json",
                                                     str(tiny_sweep["root"]))).read_text())
    assert {r[0] for r in table["data"]} == {"cla=on", "cla=off"}
    # a few parent metrics, not one per setting
    assert set(parent.data.metrics) == {"eval/avg_len/best_mean", "eval/avg_len/best_lo", "eval/avg_len/best_hi",
                                        "sweep/wall_s", "sweep/trials_ok"} | (
        {"eval/avg_len/detectable_difference"} & set(parent.data.metrics))
    assert parent.data.tags["sweep.best"] in ("cla=on", "cla=off")
    assert parent.data.tags["sweep.reference"] == "cla=on"  # the smoke preset's own value
    assert parent.data.tags["sweep.view"].endswith("runs?viewStateShareKey=sweep-dash_tiny")
    children = _children(client, tiny_sweep["parent_id"])
    assert sorted(c.info.run_name for c in children) == ["cla=off,seed=0", "cla=on,seed=0"]
    for child in children:
        assert child.data.tags["sweep.setting"] == child.info.run_name.split(",seed=")[0]
        assert child.data.params["sweep.model.cla.enabled"] in ("True", "False")
        assert child.inputs.dataset_inputs and child.inputs.dataset_inputs[0].dataset.name.startswith("playtable:")


@pytest.mark.slow
def test_sweep_champion_is_registered_and_loads_back_with_load_policy(tiny_sweep, monkeypatch):
    from mlflow.tracking import MlflowClient

    from platform.checkpoint import load_policy
    from platform.sweep.driver import champion_row

    client = MlflowClient(tiny_sweep["uri"])
    version = client.get_model_version_by_alias("sweep-dash_tiny", "champion")
    results = json.loads((tiny_sweep["sweep_dir"] / "results.json").read_text())
    row = champion_row(results["table"], results["rows"])
    result = json.loads((tiny_sweep["sweep_dir"] / "trials" / row["key"] / "result.json").read_text())
    assert version.run_id == tiny_sweep["parent_id"]
    source_run = client.get_run(version.tags["source_run_id"])
    assert source_run.data.tags["sweep.key"] == row["key"]
    assert version.tags["setting"] == source_run.data.tags["sweep.setting"] == \
        client.get_run(tiny_sweep["parent_id"]).data.tags["sweep.best"]
    assert {a.path for a in client.list_artifacts(tiny_sweep["parent_id"], "champion")} >= {
        "champion/policy.pt", "champion/config.yaml"}

    monkeypatch.setenv("MLFLOW_TRACKING_URI", tiny_sweep["uri"])
    policy, cfg = load_policy("models:/sweep-dash_tiny@champion")
    expected, _ = load_policy(result["checkpoint"])
    mine, theirs = policy.state_dict(), expected.state_dict()
    assert mine.keys() == theirs.keys() and all(torch.equal(mine[k], theirs[k]) for k in mine)
    assert cfg.model.cla.enabled == row["params"]["model.cla.enabled"]


def _render(browser: str, url: str, shot: Path, tmp: Path) -> str:
    """The DOM of `url` after the SPA rendered (virtual time), and a screenshot of it."""
    base = [browser, "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
            f"--user-data-dir={tmp / 'chrome'}", "--virtual-time-budget=25000", "--window-size=1600,1000"]
    dom = subprocess.run(base + ["--dump-dom", url], capture_output=True, text=True, timeout=180).stdout
    subprocess.run(base + [f"--screenshot={shot}", url], capture_output=True, timeout=180)
    return dom


@pytest.mark.slow
def test_mlflow_ui_shows_the_runs_table_the_child_runs_and_the_parents_results(tiny_sweep, tmp_path):
    browser = chromium()
    if browser is None:
        pytest.skip("no chromium/chromium-browser/google-chrome on PATH (CI installs chromium)")
    from mlflow.tracking import MlflowClient

    exp_id = MlflowClient(tiny_sweep["uri"]).get_experiment_by_name("mdt").experiment_id
    with mlflow_server(tiny_sweep["uri"], tmp_path) as base:
        SHOTS.mkdir(parents=True, exist_ok=True)
        parent = tiny_sweep["parent_id"]
        view = MlflowClient(tiny_sweep["uri"]).get_run(parent).data.tags["sweep.view"]
        pages = {  # screenshot name: the UI route
            "runs_table": f"#/experiments/{exp_id}/runs",
            "study_view": view,
            "parent_results": f"#/experiments/{exp_id}/runs/{parent}/artifacts/results.html",
            "parent_table": f"#/experiments/{exp_id}/runs/{parent}/artifacts/results_table.json",
        }
        dom = {}
        for name, route in pages.items():
            dom[name] = _render(browser, f"{base}/{route}", SHOTS / f"{name}.png", tmp_path)
            (SHOTS / f"{name}.html").write_text(dom[name])
        print(f"\n[test] screenshots: {' '.join(str(SHOTS / f'{n}.png') for n in pages)}", flush=True)
        # the runs table: the parent run, with the Dataset column filled from the dataset inputs
        assert "sweep-dash_tiny" in dom["runs_table"] and "playtable:" in dom["runs_table"]
        # the study's view: its child runs, named by setting and grouped by it
        for setting in ("cla=on", "cla=off"):
            assert f"{setting},seed=0" in dom["study_view"] and f"Group: {setting}" in dom["study_view"]
        # the parent: its results page, table and the one chart among its artifacts
        for name in ("results.html", "results_table.json", "dash_tiny_eval_avg_len.png", "champion"):
            assert name in dom["parent_results"], name
        assert "cla=on" in dom["parent_table"] and "cla=off" in dom["parent_table"]
        assert all((SHOTS / f"{n}.png").stat().st_size > 10_000 for n in pages)


def test_a_store_recreated_at_the_same_uri_never_gets_the_old_stores_download(tmp_path, _migrated_mlflow_db):
    from platform.dashboard import download_model, register_champion
    from platform.tracking import Tracker

    db = tmp_path / "mlflow.db"
    uri = f"sqlite:///{db}"
    got = []
    for i in range(2):  # mlflow.db deleted and trained again: version 1 of the same name, new weights
        shutil.copy(_migrated_mlflow_db, db)
        ckpt = tmp_path / f"ckpt{i}"
        ckpt.mkdir()
        (ckpt / "policy.pt").write_bytes(f"weights {i}".encode())
        (ckpt / "config.yaml").write_text(f"seed: {i}\n")
        tracker = Tracker(uri, "recreated")
        assert register_champion(tracker, "m", tracker.start_run("r"), ckpt) == 1
        got.append((download_model("models:/m@champion", uri, tmp_path / "cache") / "policy.pt").read_bytes())
    assert got == [b"weights 0", b"weights 1"]


def test_a_sqlite_store_keeps_its_artifacts_beside_its_file(tmp_path):
    """Not in the checkout's mlartifacts/ (where tests used to leave hundreds of run folders,
    and where a Ray worker's copy of the checkout would lose them); the default store's are."""
    from platform.paths import PROJECT_ROOT
    from platform.tracking import Tracker, local_artifact_location, local_store_uri

    (tmp_path / "store").mkdir()
    tracker = Tracker(f"sqlite:///{tmp_path / 'store' / 'mlflow.db'}", "beside")
    exp = tracker.client.get_experiment(tracker.experiment_id)
    assert exp.artifact_location == (tmp_path / "store" / "mlartifacts").as_uri()
    run_id = tracker.start_run("r")
    (tmp_path / "note.txt").write_text("kept")
    tracker.log_artifact(run_id, tmp_path / "note.txt")
    assert [p.read_text() for p in (tmp_path / "store" / "mlartifacts").rglob("note.txt")] == ["kept"]
    assert local_artifact_location(local_store_uri()) == (PROJECT_ROOT / "mlartifacts").as_uri()
    assert local_artifact_location("http://127.0.0.1:5000") is None  # the server decides
