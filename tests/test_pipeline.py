"""The pipeline runner end to end at toy scale: stages, skipping, retry, nested MLflow runs."""

import json
import os
import re
import signal
import subprocess
import sys
import time
import urllib.request

import pytest
import yaml

from platform.config import ConfigError
from platform.paths import PROJECT_ROOT
from platform.pipeline.cli import main as pipeline_main
from platform.pipeline.spec import load_pipeline
from tests.fixtures.mlflow_ui import mlflow_server as start_mlflow_server

TINY = [
    "env.image_size_static=32", "env.image_size_gripper=32",
    "model.image_size_static=32", "model.image_size_gripper=32", "model.mgf.image_size=32",
    "model.mgf.patch_size=8", "model.aug_shift_static=2", "model.aug_shift_gripper=2",
    "data.collect.frames_train=300", "data.collect.lang_fraction=0.05", "data.collect.parts=1",
    "train.max_steps=4", "train.batch_vis=4", "train.batch_lang=2", "train.log_every=2",
    "train.checkpoint_every=2", "train.warmup_steps=1", "train.num_threads=1",
    "eval.num_chains=2", "eval.chain_length=2", "eval.max_steps_per_task=10", "eval.num_workers=1",
]


def tiny_args(tmp_path, uri, data_root):
    sets = TINY + [f"data.root={data_root}", f"tracking.uri={uri}"]
    return [a for s in sets for a in ("--set", s)] + ["--out", str(tmp_path / "pipe")]


def write(tmp_path, spec, name="p.yaml"):
    path = tmp_path / name
    path.write_text(yaml.safe_dump(spec, sort_keys=False))
    return path


def nightly_like(name="tiny_nightly", bad_eval=False):
    return {
        "name": name, "seeds": [0, 1],
        "stages": [
            {"name": "aux", "kind": "train", "config": "configs/playtable_smoke.yaml",
             "set": {"model.mgf.enabled": True, "model.cla.enabled": True},
             "paper": {"table": "tab: MDTV ssl abalations",
                       "where": {"method": "MDT+Goal ResNets", "cla": True, "mgf": True}}},
            {"name": "noaux", "kind": "train", "config": "configs/playtable_smoke.yaml", "seeds": [0],
             "set": {"model.mgf.enabled": False, "model.cla.enabled": False},
             "paper": {"table": "tab: MDTV ssl abalations",
                       "where": {"method": "MDT+Goal ResNets", "cla": False, "mgf": False}}},
            {"name": "again", "kind": "evaluate", "inputs": {"checkpoint": "noaux.checkpoint"},
             "set": {"eval.num_chains": 0 if bad_eval else 1}},
            {"name": "compare", "kind": "compare", "inputs": {"runs": ["aux.metrics", "noaux.metrics"]},
             "metrics": {"eval/avg_len": "max"}, "min_band": 0.1,
             "effects": [{"better": "aux", "worse": "noaux", "metric": "eval/avg_len"}]},
            {"name": "report", "kind": "report",
             "inputs": {"runs": ["aux.metrics", "noaux.metrics"], "compare": "compare.result"}},
        ],
    }


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    """One tiny play-table dataset for the module (collected by the first pipeline run)."""
    return tmp_path_factory.mktemp("data")


def test_shipped_pipelines_parse_resolve_and_name_real_paper_rows(tmp_path, mlflow_uri):
    from models.registry import REGISTRY
    from platform.pipeline.compare import paper_row
    from platform.pipeline.runner import PipelineRunner

    checked = 0
    for path in sorted((PROJECT_ROOT / "pipelines").glob("*.yaml")):
        spec = load_pipeline(path)
        runner = PipelineRunner(spec, tmp_path / spec.name, [f"tracking.uri={mlflow_uri}"])
        for stage in spec.stages:
            if stage.params.get("paper"):
                assert paper_row(stage.params["paper"])["table"] == stage.params["paper"]["table"]
            if stage.kind == "train" and not stage.inputs:
                assert stage.params.get("set", {}).get("policy", "mdt") in REGISTRY, (path, stage.name)
                for seed, cfg in runner.train_configs(stage).items():  # every key and value valid
                    assert cfg.seed == seed
                    checked += 1
    assert checked >= 12
    nightly = load_pipeline(PROJECT_ROOT / "pipelines" / "nightly.yaml")
    assert [s.kind for s in nightly.stages] == ["train", "train", "train", "compare", "report"]
    assert len(nightly.seeds) >= 2, "a noise band across seeds needs at least two seeds"


def test_dry_run_lists_every_stage_and_what_it_needs(tmp_path, mlflow_uri, capsys):
    args = ["pipelines/nightly.yaml", "--dry-run", "--out", str(tmp_path), "--set", f"tracking.uri={mlflow_uri}"]
    assert pipeline_main(args) == 0
    lines = [line.split() for line in capsys.readouterr().out.splitlines() if line.strip()]
    assert [line[0] for line in lines] == ["mdt", "mdt_noaux", "mt_act", "compare", "report"]
    assert lines[4][3] == "mdt,"  # report needs the three train stages and compare
    assert all("run" in line for line in lines) and not (tmp_path / "mdt").exists()


def test_seeds_flag_replaces_the_files_seeds_and_changes_the_fingerprints(tmp_path, mlflow_uri, capsys):
    from platform.pipeline.runner import PipelineRunner
    from platform.pipeline.spec import load_pipeline

    spec = load_pipeline("pipelines/reproduce_smoke.yaml")
    runner = PipelineRunner(spec, tmp_path, [f"tracking.uri={mlflow_uri}"], None, None)
    assert sorted(runner.train_configs(spec.stage("mdt"))) == [0, 1, 2]
    base = ["pipelines/reproduce_smoke.yaml", "--dry-run", "--out", str(tmp_path), "--set", f"tracking.uri={mlflow_uri}"]
    fps = []
    for extra in ([], ["--seeds", "0"]):
        assert pipeline_main(base + extra) == 0
        fps.append({line.split()[0]: line.split()[-1] for line in capsys.readouterr().out.splitlines() if line.strip()})
    assert fps[0]["mdt"] != fps[1]["mdt"]  # one seed is another experiment, not a resume
    assert pipeline_main(base + ["--seeds", "0,x"]) == 2
    assert "--seeds '0,x'" in capsys.readouterr().err


def test_bad_references_stop_with_the_stage_and_key_named(tmp_path):
    spec = nightly_like()
    spec["stages"][2]["inputs"] = {"checkpoint": "nosuch.checkpoint"}
    with pytest.raises(ConfigError, match="stage 'again': input 'nosuch.checkpoint' names no earlier stage"):
        load_pipeline(write(tmp_path, spec))
    spec = nightly_like()
    spec["stages"][0]["sets"] = {}
    with pytest.raises(ConfigError, match="unknown key 'sets' for a train stage; did you mean 'set'"):
        load_pipeline(write(tmp_path, spec))
    spec = nightly_like()
    spec["stages"][2]["inputs"] = {"checkpoint": "aux.weights"}
    with pytest.raises(ConfigError, match="outputs checkpoint, metrics"):
        load_pipeline(write(tmp_path, spec))


@pytest.mark.slow
def test_pipeline_runs_skips_unchanged_and_nests_runs(tmp_path, mlflow_uri, data_root, ray_local,
                                                      torch_one_thread, capsys):
    from mlflow.tracking import MlflowClient

    path = write(tmp_path, nightly_like())
    args = [str(path)] + tiny_args(tmp_path, mlflow_uri, data_root)
    assert pipeline_main(args) == 0
    pipe = tmp_path / "pipe"
    for stage in ("aux", "noaux", "again", "compare", "report"):
        assert (pipe / stage / "stage.json").is_file(), stage
    aux = json.loads((pipe / "aux" / "stage.json").read_text())
    assert set(aux["outputs"]["checkpoint"]) == {"seed0", "seed1"}
    assert "eval/avg_len" in aux["outputs"]["metrics"]["seed0"]
    page = (pipe / "report" / "report.html").read_text()
    assert "MDT+Goal ResNets" in page and "data:image/png;base64," in page and "4.31" in page
    report = (pipe / "report" / "report.md").read_text()
    assert "| aux | mdt | 2 x 2 |" in report and "95 % intervals" in report
    compare = json.loads((pipe / "compare" / "compare.json").read_text())
    assert {r["status"] for r in compare["rows"]} == {"no history"}

    client = MlflowClient(mlflow_uri)
    exp = client.get_experiment_by_name("mdt")
    first = (pipe / "mlflow_run_id").read_text().strip()
    assert client.get_run(first).info.status == "FINISHED"
    stages = client.search_runs([exp.experiment_id], f"tags.mlflow.parentRunId = '{first}'")
    assert {r.data.tags["stage"] for r in stages} == {"aux", "noaux", "again", "compare", "report"}
    aux_run = next(r for r in stages if r.data.tags["stage"] == "aux")
    seeds = client.search_runs([exp.experiment_id], f"tags.mlflow.parentRunId = '{aux_run.info.run_id}'")
    assert sorted(r.data.tags["seed"] for r in seeds) == ["0", "1"]
    assert all("eval/avg_len" in r.data.metrics and "train/loss" in r.data.metrics for r in seeds)
    assert all(r.inputs.dataset_inputs and r.inputs.dataset_inputs[0].dataset.name.startswith("playtable:")
               for r in seeds)
    report_run = next(r for r in stages if r.data.tags["stage"] == "report")
    assert {"report.html", "report.md"} <= {a.path for a in client.list_artifacts(report_run.info.run_id)}
    # the best seed of the train stages by eval/avg_len, registered with the alias champion
    champion = client.get_model_version_by_alias("pipeline-tiny_nightly", "champion")
    assert champion.run_id == first and champion.tags["stage"] in ("aux", "noaux")
    assert champion.tags["source_run_id"] in {r.info.run_id for r in seeds} | {
        r.info.run_id for s in stages for r in client.search_runs(
            [exp.experiment_id], f"tags.mlflow.parentRunId = '{s.info.run_id}'")}

    # Second run, nothing changed: every stage is skipped, no checkpoint is rewritten.
    ckpts = sorted(pipe.glob("*/*/seed*/checkpoints/step_*/policy.pt"))
    mtimes = [p.stat().st_mtime for p in ckpts]
    capsys.readouterr()
    assert pipeline_main(args) == 0
    out = capsys.readouterr().out
    assert out.count("skipped") == 5 and "running" not in out
    assert [p.stat().st_mtime for p in ckpts] == mtimes
    second = (pipe / "mlflow_run_id").read_text().strip()
    assert second != first
    again = client.search_runs([exp.experiment_id], f"tags.mlflow.parentRunId = '{second}'")
    assert {r.data.tags.get("skipped") for r in again} == {"true"}

    # Rerunning one stage reruns what depends on it (the report), nothing else.
    capsys.readouterr()
    assert pipeline_main(args + ["--force", "compare"]) == 0
    out = capsys.readouterr().out
    assert "compare: running" in out and "report: running" in out
    assert "aux: unchanged" in out and "again: unchanged" in out


@pytest.mark.slow
def test_a_failed_stage_is_retried_alone(tmp_path, mlflow_uri, data_root, ray_local, torch_one_thread,
                                         capsys):
    from mlflow.tracking import MlflowClient

    spec = nightly_like("tiny_retry", bad_eval=True)
    spec["stages"] = spec["stages"][1:3]  # noaux -> again (evaluate)
    path = write(tmp_path, spec)
    args = [str(path)] + tiny_args(tmp_path, mlflow_uri, data_root)
    assert pipeline_main(args) == 1
    out = capsys.readouterr().out
    assert "stage 'again' failed" in out and "--only again" in out
    pipe = tmp_path / "pipe"
    assert (pipe / "noaux" / "stage.json").is_file() and not (pipe / "again" / "stage.json").exists()
    client = MlflowClient(mlflow_uri)
    assert client.get_run((pipe / "mlflow_run_id").read_text().strip()).info.status == "FAILED"

    ckpts = sorted(pipe.glob("noaux/*/seed*/checkpoints/step_*/policy.pt"))
    mtimes = [p.stat().st_mtime for p in ckpts]
    path.write_text(yaml.safe_dump(nightly_like("tiny_retry")["stages"][1:3] and
                                   {**spec, "stages": nightly_like("tiny_retry")["stages"][1:3]}))
    assert pipeline_main(args + ["--only", "again"]) == 0
    out = capsys.readouterr().out
    assert "again: running" in out and "noaux" not in out.replace("noaux.checkpoint", "")
    assert [p.stat().st_mtime for p in ckpts] == mtimes
    assert "eval/avg_len" in json.loads((pipe / "again" / "stage.json").read_text())["outputs"]["metrics"]["seed0"]



@pytest.mark.slow
def test_a_sweep_stage_runs_the_sweep_nested_under_its_stage(tmp_path, mlflow_uri, data_root, ray_local,
                                                               torch_one_thread):
    from mlflow.tracking import MlflowClient

    sweep = tmp_path / "mask.yaml"
    sweep.write_text(yaml.safe_dump({"name": "tiny_mask", "base": "configs/playtable_smoke.yaml",
                                     "search": {"algorithm": "grid", "seeds": [0]},
                                     "params": {"model.mgf.mask_ratio": {"grid": [0.5, 1.0]}}}))
    spec = {"name": "tiny_sweep", "stages": [{"name": "mask", "kind": "sweep", "sweep": str(sweep)}]}
    sets = [s for s in TINY if not s.startswith("eval.num_chains")] + ["eval.num_chains=1"]
    args = [str(write(tmp_path, spec)), "--out", str(tmp_path / "pipe")]
    args += [a for s in sets + [f"data.root={data_root}", f"tracking.uri={mlflow_uri}"] for a in ("--set", s)]
    assert pipeline_main(args) == 0
    done = json.loads((tmp_path / "pipe" / "mask" / "stage.json").read_text())
    rows = json.loads(open(done["outputs"]["results"]).read())["rows"]
    assert sorted(r["params"]["model.mgf.mask_ratio"] for r in rows) == [0.5, 1.0]
    client = MlflowClient(mlflow_uri)
    exp = client.get_experiment_by_name("mdt")
    (sweep_run,) = client.search_runs([exp.experiment_id], f"tags.mlflow.parentRunId = '{done['run_id']}'")
    assert sweep_run.info.run_name == "sweep-tiny_mask"  # the sweep's parent run, under the stage
    trials = client.search_runs([exp.experiment_id], f"tags.mlflow.parentRunId = '{sweep_run.info.run_id}'")
    assert len(trials) == 2

# ---------------------------------------------------------------------------------------------
# A real MLflow tracking server


def _api(base, path, body=None):
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(base + path, data=data, headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=30) as resp:
        return json.loads(resp.read())


@pytest.fixture
def mlflow_server(tmp_path):
    """`mlflow server` on 127.0.0.1 with a SQLite backend store, stopped after the test."""
    with start_mlflow_server(f"sqlite:///{tmp_path / 'server.db'}", tmp_path) as base:
        yield base


@pytest.mark.slow
def test_mlflow_server_shows_the_pipeline_run_with_nested_stages(tmp_path, mlflow_server, data_root,
                                                                 torch_one_thread):
    spec = {"name": "tiny_server", "seeds": [0], "stages": [
        {"name": "fit", "kind": "train", "config": "configs/playtable_smoke.yaml", "evaluate": False},
        {"name": "report", "kind": "report", "inputs": {"runs": ["fit.checkpoint"]},
         "metrics": ["train/loss"]},
    ]}
    sets = [s for s in TINY if not s.startswith("train.max_steps")] + ["train.max_steps=2", f"data.root={data_root}"]
    args = [str(write(tmp_path, spec)), "--tracking-uri", mlflow_server, "--out", str(tmp_path / "pipe")]
    assert pipeline_main(args + [a for s in sets for a in ("--set", s)]) == 0
    parent_id = (tmp_path / "pipe" / "mlflow_run_id").read_text().strip()

    exp = _api(mlflow_server, "/api/2.0/mlflow/experiments/get-by-name?experiment_name=mdt")["experiment"]
    parent = _api(mlflow_server, f"/api/2.0/mlflow/runs/get?run_id={parent_id}")["run"]
    assert parent["info"]["status"] == "FINISHED" and parent["info"]["run_name"] == "pipeline-tiny_server"
    found = _api(mlflow_server, "/api/2.0/mlflow/runs/search", {
        "experiment_ids": [exp["experiment_id"]],
        "filter": f"tags.mlflow.parentRunId = '{parent_id}'"})["runs"]
    stages = {r["info"]["run_name"]: r for r in found}
    assert set(stages) == {"fit", "report"}
    assert all(r["info"]["status"] == "FINISHED" for r in found)
    seeds = _api(mlflow_server, "/api/2.0/mlflow/runs/search", {
        "experiment_ids": [exp["experiment_id"]],
        "filter": f"tags.mlflow.parentRunId = '{stages['fit']['info']['run_id']}'"})["runs"]
    assert [r["info"]["run_name"] for r in seeds] == ["fit-seed0"]
    files = _api(mlflow_server, f"/api/2.0/mlflow/artifacts/list?run_id={parent_id}&path=report")["files"]
    assert {"report/report.html", "report/report.md"} <= {f["path"] for f in files}


# ---------------------------------------------------------------------------------------------
# Kill and resume (the LIBERO pretrain -> finetune pattern, on play-table smoke data)

FINETUNE_STEPS = 30


def _pretrain_pipeline(tmp_path):
    spec = {
        "name": "tiny_pretrain",
        "seeds": [0],
        "set": {"train.checkpoint_every": 5, "train.log_every": 5},
        "stages": [
            {"name": "pretrain", "kind": "train", "config": "configs/playtable_smoke.yaml",
             "evaluate": False, "set": {"train.max_steps": 4}},
            {"name": "finetune", "kind": "train", "config": "configs/playtable_smoke.yaml",
             "evaluate": False, "inputs": {"train.init_from": "pretrain.checkpoint"},
             "set": {"train.max_steps": FINETUNE_STEPS}},
            {"name": "scratch", "kind": "train", "config": "configs/playtable_smoke.yaml",
             "evaluate": False, "set": {"train.max_steps": 4}},
        ],
    }
    path = tmp_path / "pretrain.yaml"
    path.write_text(yaml.safe_dump(spec, sort_keys=False))
    return path


def _cmd(tmp_path, uri, data_root):
    sets = [s for s in TINY if not s.startswith(("train.max_steps", "train.checkpoint_every", "train.log_every"))]
    sets += [f"data.root={data_root}", f"tracking.uri={uri}"]
    return ([sys.executable, "-m", "platform.pipeline", str(_pretrain_pipeline(tmp_path)), "--out", str(tmp_path / "pipe")]
            + [a for s in sets for a in ("--set", s)])


def _latest_step(pipe):
    for marker in pipe.glob("finetune/*/seed0/checkpoints/LATEST"):
        return int(marker.read_text().strip().split("_")[-1])
    return 0


@pytest.mark.slow
def test_killed_during_finetune_resumes_finetune_without_redoing_pretrain(tmp_path, mlflow_uri, data_root):
    from mlflow.tracking import MlflowClient

    pipe = tmp_path / "pipe"
    env = {**os.environ, "PYTHONPATH": str(PROJECT_ROOT)}
    with open(tmp_path / "first.log", "w") as log:
        proc = subprocess.Popen(_cmd(tmp_path, mlflow_uri, data_root), cwd=PROJECT_ROOT, stdout=log,
                                stderr=subprocess.STDOUT, start_new_session=True, env=env)
        deadline = time.time() + 600
        while time.time() < deadline and proc.poll() is None and _latest_step(pipe) < 10:
            time.sleep(0.2)
        os.killpg(proc.pid, signal.SIGKILL)  # the whole process group, as a crash or OOM would
        proc.wait()
    first = (tmp_path / "first.log").read_text()
    killed_at = _latest_step(pipe)
    assert killed_at >= 10, first[-3000:]
    assert (pipe / "pretrain" / "stage.json").is_file(), first[-3000:]
    assert not (pipe / "finetune" / "stage.json").exists(), "finetune finished before the kill"
    pre_ckpts = sorted(pipe.glob("pretrain/*/seed0/checkpoints/step_*/policy.pt"))
    pre_mtimes = [p.stat().st_mtime for p in pre_ckpts]
    killed_run = (pipe / "mlflow_run_id").read_text().strip()

    second = subprocess.run(_cmd(tmp_path, mlflow_uri, data_root), cwd=PROJECT_ROOT, capture_output=True,
                            text=True, timeout=900, env=env)
    out = second.stdout + second.stderr
    assert second.returncode == 0, out[-3000:]
    assert "pretrain: unchanged" in out and "finetune: running" in out
    resumed = re.search(r"\[train\] resuming from .*step_(\d+) at step (\d+)", out)
    assert resumed, out[-3000:]
    assert int(resumed[2]) >= killed_at
    assert [p.stat().st_mtime for p in pre_ckpts] == pre_mtimes, "stage 1 was redone"
    done = json.loads((pipe / "finetune" / "stage.json").read_text())
    assert done["outputs"]["checkpoint"]["seed0"].endswith(f"step_{FINETUNE_STEPS:07d}")
    pretrain_ckpt = json.loads((pipe / "pretrain" / "stage.json").read_text())["outputs"]["checkpoint"]["seed0"]
    cfg = yaml.safe_load(open(os.path.join(done["outputs"]["checkpoint"]["seed0"], "config.yaml")))
    assert cfg["train"]["init_from"] == pretrain_ckpt  # stage 2 starts from stage 1's weights
    assert (pipe / "scratch" / "stage.json").is_file()
    scratch_cfg = yaml.safe_load(open(os.path.join(
        json.loads((pipe / "scratch" / "stage.json").read_text())["outputs"]["checkpoint"]["seed0"], "config.yaml")))
    assert scratch_cfg["train"]["init_from"] == ""
    assert MlflowClient(mlflow_uri).get_run(killed_run).info.status == "KILLED"


# ---------------------------------------------------------------------------------------------
# Joining an existing Ray cluster


@pytest.mark.slow
def test_pipeline_joins_a_running_ray_cluster_and_ships_the_code(tmp_path, mlflow_uri, data_root, ray_local):
    """`--ray-address` of a cluster this test started: the checkout goes up as runtime_env
    working_dir (a non-local address); the seeds train as Ray tasks and evaluate there."""
    address = ray_local.get_runtime_context().gcs_address
    spec = {"name": "tiny_cluster", "seeds": [0, 1], "stages": [
        {"name": "fit", "kind": "train", "config": "configs/playtable_smoke.yaml",
         "resources": {"num_cpus": 1}}]}  # each seed trains as a task on that cluster
    sets = [s for s in TINY if not s.startswith("eval.num_chains")] + ["eval.num_chains=1", f"data.root={data_root}"]
    cmd = ([sys.executable, "-m", "platform.pipeline", str(write(tmp_path, spec)), "--out", str(tmp_path / "pipe"),
            "--ray-address", address, "--tracking-uri", mlflow_uri] + [a for s in sets for a in ("--set", s)])
    out = subprocess.run(cmd, cwd=PROJECT_ROOT, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, (out.stdout + out.stderr)[-3000:]
    done = json.loads((tmp_path / "pipe" / "fit" / "stage.json").read_text())
    assert "eval/avg_len" in done["outputs"]["metrics"]["seed0"]
    assert "eval/avg_len" in done["outputs"]["metrics"]["seed1"]
    jobs = [j for j in ray_local._private.state.jobs() if "platform.pipeline" in (j.get("Entrypoint") or "")]
    assert len(jobs) == 1 and jobs[0]["IsDead"], "the pipeline did not run as a job of this cluster"
