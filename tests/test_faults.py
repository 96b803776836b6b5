"""Faults injected for real (issue 24): a tracking server that answers 503 for a while (a real
HTTP proxy on 127.0.0.1 in front of a real `mlflow server`), truncated and corrupted checkpoint
files and trial results, a full disk (a real tmpfs), and a tracking outage at the end of a run.
Every file is written by the real tool before it is damaged."""

from __future__ import annotations

import http.client
import json
import math
import os
import re
import shutil
import subprocess
import sys
import threading
import time
import urllib.parse
import uuid
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest
import torch

from platform.checkpoint import (
    MANIFEST,
    CheckpointError,
    checkpoint_problem,
    latest_checkpoint,
    load_weights,
    write_checkpoint,
)
from platform.tracking import Tracker, TrackingUnavailable, resume_or_start_run
from tests.fixtures.calvin_official import write_official_calvin_split
from tests.fixtures.mlflow_ui import mlflow_server
from tests.test_reliability_runs import run, train_cmd

HTTP_KNOBS = ("MLFLOW_HTTP_REQUEST_TIMEOUT", "MLFLOW_HTTP_REQUEST_MAX_RETRIES",
              "MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR")
FAST = {"timeout_s": 10, "max_retries": 0, "backoff_factor": 0}  # every 503 reaches our code


@pytest.fixture(autouse=True)
def _restore_http_knobs(monkeypatch):
    """Tracker sets MLflow's HTTP knobs in os.environ: give other tests theirs back."""
    for name in HTTP_KNOBS:
        if name in os.environ:
            monkeypatch.setenv(name, os.environ[name])
        else:
            monkeypatch.delenv(name, raising=False)


# ---- a real server behind a real, flaky proxy ------------------------------------------------
class FlakyProxy:
    """An HTTP proxy on 127.0.0.1 that forwards every request to `upstream`, except that it
    answers 503 to the next N requests whose path contains a fragment (`fail`)."""

    def __init__(self, upstream: str) -> None:
        self.upstream = urllib.parse.urlsplit(upstream)
        self.faults: dict[str, float] = {}
        self.refused: dict[str, int] = {}
        self.lock = threading.Lock()
        proxy = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args) -> None:  # quiet
                pass

            def _forward(self) -> None:
                body = self.rfile.read(int(self.headers.get("Content-Length") or 0))
                if proxy._refuse(self.path):
                    self.send_response(503)
                    self.send_header("Content-Length", "19")
                    self.end_headers()
                    self.wfile.write(b"Service Unavailable")
                    return
                conn = http.client.HTTPConnection(proxy.upstream.hostname, proxy.upstream.port, timeout=60)
                headers = {k: v for k, v in self.headers.items() if k.lower() not in ("host", "connection")}
                conn.request(self.command, self.path, body=body, headers=headers)
                resp = conn.getresponse()
                data = resp.read()
                self.send_response(resp.status)
                for k, v in resp.getheaders():
                    if k.lower() not in ("transfer-encoding", "connection", "content-length"):
                        self.send_header(k, v)
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)
                conn.close()

            do_GET = do_POST = do_PUT = do_DELETE = do_PATCH = _forward

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.uri = f"http://127.0.0.1:{self.server.server_address[1]}"
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    def fail(self, fragment: str, times: float = math.inf) -> None:
        """Answer 503 to the next `times` requests whose path contains `fragment`."""
        with self.lock:
            self.faults[fragment], self.refused[fragment] = times, 0

    def heal(self) -> None:
        """Forward everything again."""
        with self.lock:
            self.faults.clear()

    def _refuse(self, path: str) -> bool:
        with self.lock:
            for fragment, left in self.faults.items():
                if fragment in path and left > 0:
                    self.faults[fragment] = left - 1
                    self.refused[fragment] += 1
                    return True
        return False


@pytest.fixture(scope="module")
def server(tmp_path_factory, _migrated_mlflow_db):
    """One real `mlflow server` (SQLite) for this module; yields its URL."""
    root = tmp_path_factory.mktemp("fault_server")
    shutil.copy(_migrated_mlflow_db, root / "server.db")
    with mlflow_server(f"sqlite:///{root / 'server.db'}", root) as base:
        yield base


@pytest.fixture
def proxy(server):
    """A fresh flaky proxy in front of the module's server."""
    p = FlakyProxy(server)
    yield p
    p.server.shutdown()
    p.server.server_close()


def _runs(tracker: Tracker) -> list[str]:
    return [r.info.run_id for r in tracker.client.search_runs([tracker.experiment_id])]


@pytest.mark.slow  # the module's mlflow server takes 10-30 s to start
def test_three_503s_on_resume_reuse_the_run_instead_of_starting_a_new_one(proxy, tmp_path):
    tracker = Tracker(proxy.uri, f"resume-{uuid.uuid4().hex[:6]}", http=FAST)
    first, new = resume_or_start_run(tracker, tmp_path / "mlflow_run_id", "r")
    assert new
    proxy.fail("runs/get", 3)
    again, new = resume_or_start_run(tracker, tmp_path / "mlflow_run_id", "r")
    assert proxy.refused["runs/get"] == 3  # the server really was unavailable, three times
    assert (again, new) == (first, False)
    assert _runs(tracker) == [first] and (tmp_path / "mlflow_run_id").read_text().strip() == first


@pytest.mark.slow  # the module's mlflow server takes 10-30 s to start
def test_a_server_that_keeps_failing_stops_the_resume_naming_the_server_and_the_run(proxy, tmp_path):
    tracker = Tracker(proxy.uri, f"down-{uuid.uuid4().hex[:6]}", http=FAST)
    first, _ = resume_or_start_run(tracker, tmp_path / "mlflow_run_id", "r")
    proxy.fail("runs/get")
    t0 = time.monotonic()
    with pytest.raises(TrackingUnavailable, match=rf"{proxy.uri}.*run {first}"):
        resume_or_start_run(tracker, tmp_path / "mlflow_run_id", "r")
    waited = time.monotonic() - t0
    assert proxy.refused["runs/get"] >= 3 and waited < 10.0, waited  # retried, bounded
    proxy.heal()
    assert _runs(tracker) == [first]  # no second run


@pytest.mark.slow  # the module's mlflow server takes 10-30 s to start
def test_only_a_run_the_server_says_does_not_exist_starts_a_new_one(proxy, tmp_path):
    tracker = Tracker(proxy.uri, f"gone-{uuid.uuid4().hex[:6]}", http=FAST)
    gone = uuid.uuid4().hex
    (tmp_path / "mlflow_run_id").write_text(gone)
    run_id, new = resume_or_start_run(tracker, tmp_path / "mlflow_run_id", "r")
    assert new and run_id != gone and (tmp_path / "mlflow_run_id").read_text().strip() == run_id


@pytest.mark.slow  # the module's mlflow server takes 10-30 s to start
def test_replay_behind_503s_sends_the_journal_to_the_same_run(proxy, tmp_path):
    from platform.tracking_buffer import RunTracking, replay_run_dir

    tracker = Tracker(proxy.uri, f"replay-{uuid.uuid4().hex[:6]}", http=FAST)
    run_id = tracker.start_run("r")
    proxy.fail("runs/log-batch")  # the run's metrics never get through while it trains
    tracking = RunTracking(tracker, run_id, tmp_path, retry_s=0.2, flush_timeout_s=0.5, log=lambda m: None)
    for step in range(1, 6):
        tracking.log_metrics({"train/loss": 1.0 / step}, step)
    assert not tracking.finish("FINISHED")
    proxy.heal()
    proxy.fail("runs/get", 3)  # and replay meets a server that is briefly unavailable
    (out,) = replay_run_dir(tmp_path, log=lambda m: None)
    assert out["run_id"] == run_id and not out["error"]
    assert _runs(tracker) == [run_id]
    assert sorted(m.step for m in tracker.client.get_metric_history(run_id, "train/loss")) == [1, 2, 3, 4, 5]


# ---- training behind the proxy (real processes) --------------------------------------------
@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("calvin")
    write_official_calvin_split(root, image_size=32, gripper_size=32, validation=False)
    return root


@pytest.mark.slow
def test_a_dataset_input_refused_at_the_end_of_a_run_is_sent_by_replay(data, proxy, tmp_path):
    from mlflow.tracking import MlflowClient

    run_dir = tmp_path / "run"
    sets = [f"tracking.uri={proxy.uri}", "tracking.experiment=faults-dataset", "tracking.flush_timeout_s=2",
            "tracking.retry_s=0.5", "tracking.http_max_retries=0", "train.max_steps=2"]
    proxy.fail("runs/log-inputs")  # the server takes everything but the dataset input
    out = run(train_cmd(run_dir, data, *sets), timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    assert proxy.refused["runs/log-inputs"] >= 1 and "not synced" in out.stdout
    run_id = (run_dir / "mlflow_run_id").read_text().strip()
    client = MlflowClient(proxy.uri)
    assert not client.get_run(run_id).inputs.dataset_inputs
    proxy.heal()
    replayed = run([sys.executable, "-m", "platform.replay", str(run_dir)], timeout=300)
    assert replayed.returncode == 0 and "nothing left owed" in replayed.stdout, replayed.stdout + replayed.stderr
    inputs = client.get_run(run_id).inputs.dataset_inputs
    expected = json.loads((run_dir / "dataset.json").read_text())
    assert [(i.dataset.name, i.dataset.digest) for i in inputs] == [(expected["name"], expected["digest"])]
    assert client.get_run(run_id).info.status == "FINISHED"

    # the same run, resumed while the server answers 503 to its first three run lookups
    proxy.fail("runs/get", 3)
    resumed = run(train_cmd(run_dir, data, *sets, resume=True), timeout=300)
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    assert proxy.refused["runs/get"] == 3
    assert (run_dir / "mlflow_run_id").read_text().strip() == run_id
    exp = client.get_experiment_by_name("faults-dataset")
    assert [r.info.run_id for r in client.search_runs([exp.experiment_id])] == [run_id]


# ---- checkpoints: truncated, corrupted, pruned ---------------------------------------------
def _write(root: Path, step: int, keep: int = 2) -> Path:
    """A checkpoint as write_checkpoint writes it (a small policy, a real torch trainer file)."""
    gen = torch.Generator().manual_seed(step)
    weights = {"ema": {"w": torch.randn(64, 64, generator=gen)}, "weights": {"w": torch.randn(64, 64, generator=gen)},
               "policy": "mdt"}
    return write_checkpoint(root, step, weights, "policy: mdt\n", {"n": step},
                            trainer_save=lambda p: torch.save({"optimizer": torch.randn(64, 64), "step": step}, p),
                            keep=keep)


def _truncate(path: Path) -> None:
    with open(path, "r+b") as f:
        f.truncate(path.stat().st_size // 2)


@pytest.mark.parametrize("name", ["policy.pt", "trainer.ckpt"])
def test_a_truncated_file_in_latest_falls_back_to_the_older_complete_checkpoint(tmp_path, capsys, name):
    older, newest = _write(tmp_path, 2), _write(tmp_path, 4)
    assert (tmp_path / "LATEST").read_text().strip() == newest.name
    assert latest_checkpoint(tmp_path) == newest
    _truncate(newest / name)
    assert latest_checkpoint(tmp_path) == older
    err = capsys.readouterr().err
    assert str(newest / name) in err and "truncated" in err and str(older) in err


def test_a_checkpoint_from_before_manifests_is_judged_by_whether_its_files_load(tmp_path, capsys):
    older, newest = _write(tmp_path, 2), _write(tmp_path, 4)
    for ckpt in (older, newest):
        (ckpt / MANIFEST).unlink()
    assert latest_checkpoint(tmp_path) == newest  # complete: every file loads
    _truncate(newest / "trainer.ckpt")
    assert latest_checkpoint(tmp_path) == older
    assert str(newest / "trainer.ckpt") in capsys.readouterr().err


def test_no_complete_checkpoint_at_all_is_an_error_naming_the_file(tmp_path):
    only = _write(tmp_path, 2)
    _truncate(only / "policy.pt")
    with pytest.raises(CheckpointError, match=rf"{only / 'policy.pt'}: .* bytes, but"):
        latest_checkpoint(tmp_path)


def test_pruning_never_removes_the_newest_complete_checkpoint(tmp_path):
    first, second = _write(tmp_path, 2), _write(tmp_path, 4)
    _truncate(second / "policy.pt")  # damaged after it was written
    third = _write(tmp_path, 6)  # keep 2: the damaged one goes, the complete older one stays
    assert sorted(p.name for p in tmp_path.glob("step_*")) == [first.name, third.name]
    (third / "trainer.ckpt").write_bytes(b"")  # the newest is damaged too
    assert latest_checkpoint(tmp_path) == first


def test_load_weights_of_a_corrupted_policy_pt_raises_checkpoint_error_naming_the_file(tmp_path):
    ckpt = _write(tmp_path, 2)
    assert torch.equal(load_weights(ckpt)["ema"]["w"], torch.load(ckpt / "policy.pt")["ema"]["w"])
    data = bytearray((ckpt / "policy.pt").read_bytes())
    data[len(data) // 2] ^= 0xFF  # one flipped byte inside the tensor data: torch.load takes it
    (ckpt / "policy.pt").write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=rf"{ckpt / 'policy.pt'}: its sha256 differs"):
        load_weights(ckpt)
    assert checkpoint_problem(ckpt) is not None


def test_load_policy_of_a_corrupted_policy_pt_raises_checkpoint_error_naming_the_file(tmp_path):
    from models.registry import build_policy
    from platform.checkpoint import load_policy
    from platform.config import dump_yaml
    from tests.test_reliability_inputs import _small_cfg

    cfg = _small_cfg()
    state = build_policy(cfg.policy, cfg.model).state_dict()
    ckpt = write_checkpoint(tmp_path, 5, {"ema": state, "weights": state, "policy": cfg.policy}, dump_yaml(cfg), {})
    load_policy(ckpt)  # as written: loads
    data = bytearray((ckpt / "policy.pt").read_bytes())
    data[len(data) // 2] ^= 0xFF  # inside the tensor data: torch.load and load_state_dict take it
    (ckpt / "policy.pt").write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=rf"{ckpt / 'policy.pt'}: its sha256 differs"):
        load_policy(ckpt)


def test_a_checkpoint_from_before_action_normalisation_loads_and_acts_as_it_did(tmp_path):
    import torch

    from models.policy import Goal
    from models.registry import build_policy
    from platform.checkpoint import load_policy
    from platform.config import dump_yaml
    from tests.test_models_mdt import INSTR, make_obs
    from tests.test_reliability_inputs import _small_cfg

    cfg = _small_cfg()
    torch.manual_seed(0)
    pol = build_policy(cfg.policy, cfg.model).eval()
    old = {k: v for k, v in pol.state_dict().items() if k not in pol.DEFAULTED_BUFFERS}
    assert len(old) == len(pol.state_dict()) - 3  # what a checkpoint of b142b60 holds
    ckpt = write_checkpoint(tmp_path, 5, {"ema": old, "weights": old, "policy": cfg.policy}, dump_yaml(cfg), {})
    loaded, _ = load_policy(ckpt)
    obs, noise = make_obs(loaded.cfg, 2, seed=1), torch.randn(2, cfg.model.action_chunk, cfg.model.action_dim)
    assert torch.equal(loaded.predict_actions(obs, Goal(lang=INSTR[:2]), noise),
                       pol.predict_actions(obs, Goal(lang=INSTR[:2]), noise))
    broken = {k: v for k, v in old.items() if not k.endswith("robot_obs_std")}  # not a defaulted one
    ckpt = write_checkpoint(tmp_path, 6, {"ema": broken, "weights": broken, "policy": cfg.policy}, dump_yaml(cfg), {})
    with pytest.raises(CheckpointError, match="robot_obs_std"):
        load_policy(ckpt)


def test_a_trainer_state_from_before_action_normalisation_resumes_with_its_defaults():
    import torch

    from models.registry import build_policy
    from platform.module import PolicyModule
    from tests.test_reliability_inputs import _small_cfg

    cfg = _small_cfg()
    module = PolicyModule(build_policy(cfg.policy, cfg.model), cfg.train, cfg.seed)
    saved: dict = {}
    module.on_save_checkpoint(saved)
    old = lambda d, pre="": {k: v for k, v in d.items()  # noqa: E731 - what b142b60 wrote
                             if k.removeprefix(pre) not in module.policy.DEFAULTED_BUFFERS}
    checkpoint = {"state_dict": old(module.state_dict(), "policy."), "ema_state": old(saved["ema_state"])}
    module.on_load_checkpoint(checkpoint)
    module.load_state_dict(checkpoint["state_dict"])  # strict, as Lightning loads it after the hook
    assert set(module.ema_state) == set(module.policy.state_dict())
    assert torch.equal(module.policy.action_scale, torch.ones(cfg.model.action_dim))


@pytest.mark.slow
def test_resume_with_a_truncated_trainer_ckpt_continues_from_the_older_checkpoint(data, tmp_path,
                                                                                  torch_one_thread):
    import logging

    from platform.benchmarks import finalize
    from platform.config import load_config
    from platform.train import train

    def cfg(max_steps: int):
        return finalize(load_config(None, [
            "data.benchmark=calvin", f"data.calvin.path={data}", "model.image_size_static=32",
            "model.image_size_gripper=32", "model.mgf.image_size=32", "model.mgf.patch_size=8",
            "model.aug_shift_static=2", "model.aug_shift_gripper=2", f"train.max_steps={max_steps}",
            "train.batch_vis=4", "train.batch_lang=2", "train.checkpoint_every=2", "train.log_every=1",
            "train.warmup_steps=2", "train.num_threads=1"]))

    run_dir = tmp_path / "run"
    train(cfg(4), run_dir)
    ckpts = run_dir / "checkpoints"
    _truncate(ckpts / "step_0000004" / "trainer.ckpt")
    seen: list[int] = []
    lines: list[str] = []

    class Lines(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            lines.append(record.getMessage())

    lightning_log = logging.getLogger("lightning.pytorch")  # Lightning's own, not propagated
    handler = Lines(logging.INFO)
    lightning_log.addHandler(handler)
    try:
        final = train(cfg(6), run_dir, resume=True, on_metrics=lambda m, s: seen.append(s))
    finally:
        lightning_log.removeHandler(handler)
    assert seen[0] == 3, "resumed from step 2, the newest complete checkpoint"
    assert final.name == "step_0000006" and checkpoint_problem(final) is None
    assert any("Restoring states from the checkpoint" in line for line in lines)  # the handler hears it
    assert not [line for line in lines if "weights_only" in line]


# ---- a full disk ---------------------------------------------------------------------------
@pytest.fixture
def small_disk(tmp_path):
    """A real 64 MB tmpfs (a tiny checkpoint is about 50 MB: the second one does not fit)."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    try:
        out = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64m", "tmpfs", str(mnt)],
                             capture_output=True, text=True, timeout=30)
    except FileNotFoundError:
        pytest.skip("no `mount` command here: a full disk needs a small real file system")
    if out.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root / CAP_SYS_ADMIN): {out.stderr.strip()}")
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)], capture_output=True, timeout=30)


@pytest.mark.slow
def test_a_full_disk_stops_training_with_one_line_naming_the_directory_and_the_space(data, small_disk,
                                                                                    tmp_path, mlflow_uri):
    from platform.train import NO_SPACE_EXIT

    run_dir = small_disk / "run"
    out = run(train_cmd(run_dir, data, f"tracking.uri={mlflow_uri}", "train.max_steps=6",
                        "train.checkpoint_every=2"), timeout=300)
    assert out.returncode == NO_SPACE_EXIT, out.stdout + out.stderr
    assert "Traceback" not in out.stderr, out.stderr
    last = out.stderr.strip().splitlines()[-1]
    assert last.startswith(f"error: {run_dir / 'checkpoints'}: no space left on device (needs about "), last
    m = re.search(r"needs about ([\d.]+) MB, ([\d.]+) MB free\)$", last)
    assert m and float(m[1]) > float(m[2]), last
    assert not list((run_dir / "checkpoints").glob(".tmp_*"))  # the failed write left nothing
    kept = latest_checkpoint(run_dir / "checkpoints")  # what stays is complete
    assert kept is None or checkpoint_problem(kept) is None


# ---- trial results ---------------------------------------------------------------------------
def test_a_truncated_result_json_is_named_and_its_trial_counts_as_unfinished(tmp_path, capsys):
    from platform.files import atomic_write_text
    from platform.sweep.trials import ResultError, finished_result, read_result

    run_dir = tmp_path / "trials" / "k"
    atomic_write_text(run_dir / "result.json", json.dumps({"eval/avg_len": 1.5, "units": {}}))
    assert finished_result(run_dir) == {"eval/avg_len": 1.5, "units": {}}
    _truncate(run_dir / "result.json")
    assert finished_result(run_dir) is None  # run again: it resumes from its checkpoint
    out = capsys.readouterr().out
    assert str(run_dir / "result.json") in out and "running this trial again" in out
    with pytest.raises(ResultError, match=rf"{run_dir / 'result.json'}: not a readable trial result"):
        read_result(tmp_path, "k")


# ---- the sweep champion --------------------------------------------------------------------
def test_an_unfinished_sweep_registers_no_champion_and_ends_failed(tmp_path, mlflow_uri, capsys):
    from platform.sweep.driver import end_sweep_run
    from platform.sweep.results import build_table
    from platform.sweep.spec import SweepSpec

    tracker = Tracker(mlflow_uri, "sweep-champion")
    spec = SweepSpec(name="partial", base="configs/playtable_smoke.yaml", params={"x": {"grid": [1, 2]}})
    rows = []
    for x, key in ((1, "a"), (2, "b")):
        ckpt = _write(tmp_path / "trials" / key / "checkpoints", 2)
        (tmp_path / "trials" / key / "result.json").write_text(json.dumps({"checkpoint": str(ckpt)}))
        rows.append({"key": key, "params": {"x": x}, "seed": 0, "units": {"eval/avg_len": [x, x + 1]},
                     "metrics": {"eval/avg_len": x + 0.5}})
    table = build_table(rows, ["x"], ["eval/avg_len"], "eval/avg_len", "max", None, counts=("eval/avg_len",))

    def registered() -> list:
        return tracker.client.search_model_versions("name = 'sweep-partial'")

    parent = tracker.start_run("sweep-partial")
    assert end_sweep_run(tracker, spec, tmp_path, parent, table, rows, done=2, expected=3) == "FAILED"
    assert registered() == [] and "2 of 3 trials finished: no champion" in capsys.readouterr().out
    assert tracker.client.get_run(parent).info.status == "FAILED"
    parent = tracker.start_run("sweep-partial")
    assert end_sweep_run(tracker, spec, tmp_path, parent, table, rows, done=3, expected=3) == "FINISHED"
    assert len(registered()) == 1  # the same table, every trial finished: registered


def test_the_run_id_check_distinguishes_missing_from_unanswered():
    from mlflow.exceptions import MlflowException
    from mlflow.protos.databricks_pb2 import ENDPOINT_NOT_FOUND, RESOURCE_DOES_NOT_EXIST

    from platform.tracking import run_missing

    assert run_missing(MlflowException("no run", error_code=RESOURCE_DOES_NOT_EXIST))
    assert not run_missing(MlflowException("a proxy's 404 page", error_code=ENDPOINT_NOT_FOUND))
    assert not run_missing(TimeoutError("timed out"))
