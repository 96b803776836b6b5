"""Faults injected for real into running work: a second process in a run directory, a tracking
server that is missing, killed and restarted, or never comes back, NaN in a copied dataset
(issue 16, "Done when"). Processes are the real commands; the server is a real `mlflow server`
on 127.0.0.1 started by the test."""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from platform.locks import DirLockedError, exclusive_dir, holder
from platform.paths import PROJECT_ROOT
from tests.fixtures.calvin_official import write_official_calvin_split


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


CONFIG = "configs/playtable_smoke.yaml"
TINY = ["data.benchmark=calvin", "model.image_size_static=32", "model.image_size_gripper=32",
        "model.mgf.image_size=32", "model.mgf.patch_size=8", "model.aug_shift_static=2",
        "model.aug_shift_gripper=2", "train.batch_vis=4", "train.batch_lang=2", "train.warmup_steps=2",
        "train.num_threads=1", "train.log_every=1"]


def train_cmd(run_dir: Path, data: Path, *sets: str, resume: bool = False) -> list[str]:
    """`python -m platform.train` on the tiny CALVIN fixture (32 px, one thread, no eval)."""
    cmd = [sys.executable, "-m", "platform.train", CONFIG, "--no-eval",
           "--run-dir", str(run_dir)] + (["--resume"] if resume else [])
    for item in [f"data.calvin.path={data}", *TINY, *sets]:
        cmd += ["--set", item]
    return cmd


def run(cmd: list[str], timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, cwd=PROJECT_ROOT, capture_output=True, text=True, timeout=timeout)


def spawn(cmd: list[str], log: Path) -> subprocess.Popen:
    return subprocess.Popen(cmd, cwd=PROJECT_ROOT, stdout=open(log, "w"), stderr=subprocess.STDOUT, text=True)


def wait_for(cond, timeout: float, what: str, proc: subprocess.Popen | None = None, log: Path | None = None):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        value = cond()
        if value:
            return value
        if proc is not None and proc.poll() is not None:
            pytest.fail(f"process ended (rc {proc.returncode}) before {what}:\n{log.read_text() if log else ''}")
        time.sleep(0.1)
    pytest.fail(f"timed out after {timeout} s waiting for {what}")


def journal_steps(run_dir: Path) -> list[dict]:
    """The metric records a run's journal holds (all its MLflow runs)."""
    out = []
    for path in sorted(run_dir.glob("tracking/*/metrics.jsonl")):
        out += [json.loads(line) for line in path.read_text().splitlines() if line.endswith("}")]
    return out


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("calvin")
    write_official_calvin_split(root, image_size=32, gripper_size=32, validation=False)
    return root


# ---- the run-dir lock ------------------------------------------------------------------------
HOLD = ("import sys, time\nfrom platform.locks import exclusive_dir\n"
        "with exclusive_dir(sys.argv[1], 'train', resume=False):\n"
        "    print('held', flush=True)\n    time.sleep(120)\n")


def test_a_second_process_is_refused_naming_the_holder_and_a_dead_holder_needs_resume(tmp_path):
    d = tmp_path / "run"
    p = subprocess.Popen([sys.executable, "-c", HOLD, str(d)], cwd=PROJECT_ROOT, stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "held"
        for resume in (False, True):  # a live holder wins even over --resume
            with pytest.raises(DirLockedError, match=rf"in use by train process {p.pid} on "):
                with exclusive_dir(d, "train", resume=resume):
                    pass
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait(30)
    assert holder(d)["state"] == "held"  # killed: it never let go cleanly
    with pytest.raises(DirLockedError, match=rf"process {p.pid} .*died here without finishing; continue it with --resume"):
        with exclusive_dir(d, "train", resume=False):
            pass
    with exclusive_dir(d, "train", resume=True):
        with exclusive_dir(d, "train", resume=False):  # re-entrant in one process
            assert holder(d)["pid"] == os.getpid()
    assert holder(d)["state"] == "released"
    with exclusive_dir(d, "train", resume=False):  # after a clean end anyone may start
        pass


# ---- a missing server ------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["refused", "silent"])
def test_a_missing_tracking_server_is_reported_within_10_s(data, tmp_path, kind):
    port = free_port()
    sets = ["train.max_steps=2"]
    listener = None
    if kind == "silent":  # accepts connections, never answers: only the timeout ends it
        listener = socket.socket()
        listener.bind(("127.0.0.1", port))
        listener.listen(8)
        sets.append("tracking.connect_timeout_s=2")
    cmd = train_cmd(tmp_path / "run", data, *sets, f"tracking.uri=http://127.0.0.1:{port}")
    t0 = time.monotonic()
    try:
        out = run(cmd, timeout=120)
    finally:
        if listener is not None:
            listener.close()
    elapsed = time.monotonic() - t0
    print(f"[measured] missing server ({kind}) reported after {elapsed:.1f} s (process start included)")
    assert out.returncode == 2, out.stdout + out.stderr
    err = out.stderr.strip().splitlines()[-1]
    assert err.startswith(f"error: MLflow tracking server http://127.0.0.1:{port} is not reachable")
    assert "sqlite:///" in err and "leave tracking.uri empty" in err
    assert elapsed < 10.0
    assert not (tmp_path / "run" / "checkpoints").exists()  # nothing started


# ---- two trains in one run dir ---------------------------------------------------------------
@pytest.mark.slow
def test_two_concurrent_trains_on_one_run_dir_the_second_fails_at_once(data, tmp_path, mlflow_uri):
    from mlflow.tracking import MlflowClient

    from platform.checkpoint import latest_checkpoint, load_policy

    run_dir, log = tmp_path / "run", tmp_path / "first.log"
    first = spawn(train_cmd(run_dir, data, "name=first", "train.max_steps=40", "train.checkpoint_every=5",
                            f"tracking.uri={mlflow_uri}"), log)
    try:
        wait_for(lambda: holder(run_dir).get("pid") == first.pid and (run_dir / "mlflow_run_id").is_file(),
                 300, "the first train to hold its run dir", first, log)
        t0 = time.monotonic()
        second = run(train_cmd(run_dir, data, "name=second", "train.max_steps=40",
                               f"tracking.uri={mlflow_uri}"), timeout=120)
        elapsed = time.monotonic() - t0
        assert first.poll() is None, "the first train must still run while the second is refused"
    finally:
        rc = first.wait(600)
    print(f"[measured] second train refused after {elapsed:.1f} s (process start included)")
    assert second.returncode == 2 and elapsed < 60
    assert f"is in use by train process {first.pid}" in second.stderr
    assert rc == 0, log.read_text()
    ckpts = sorted((run_dir / "checkpoints").glob("step_*"))
    assert ckpts and latest_checkpoint(run_dir / "checkpoints").name == "step_0000040"
    for c in ckpts:  # every surviving step is the first run's
        assert "name: first" in (c / "config.yaml").read_text()
    assert load_policy(ckpts[-1])[1].name == "first"
    client = MlflowClient(mlflow_uri)
    runs = client.search_runs([client.get_experiment_by_name("mdt").experiment_id])
    assert [r.info.run_name for r in runs] == ["first-seed0"]  # the second created no run


@pytest.mark.slow
def test_a_killed_train_resumes_and_mlflow_gets_every_step_once(data, tmp_path, mlflow_uri):
    """SIGKILL after steps logged past the last checkpoint: --resume recomputes them, and the
    journal keeps the server from getting them twice (the resume step used to appear twice)."""
    from mlflow.tracking import MlflowClient

    run_dir, log = tmp_path / "run", tmp_path / "first.log"
    sets = ["train.max_steps=12", "train.checkpoint_every=4", f"tracking.uri={mlflow_uri}"]
    first = spawn(train_cmd(run_dir, data, *sets), log)
    try:
        wait_for(lambda: any(r["step"] % 4 in (1, 2) and r["step"] > 4 for r in journal_steps(run_dir)),
                 400, "steps logged past a checkpoint", first, log)
    finally:
        first.send_signal(signal.SIGKILL)
        first.wait(60)
    logged = {r["step"] for r in journal_steps(run_dir)}
    last = int((run_dir / "checkpoints" / "LATEST").read_text().strip().split("_")[-1])
    assert max(logged) > last  # some steps will be computed again
    fresh = run(train_cmd(run_dir, data, *sets))
    assert fresh.returncode == 2 and "died here without finishing; continue it with --resume" in fresh.stderr
    out = run(train_cmd(run_dir, data, *sets, resume=True))
    assert out.returncode == 0, out.stdout + out.stderr
    client = MlflowClient(mlflow_uri)
    run_id = (run_dir / "mlflow_run_id").read_text().strip()
    assert _history(client, run_id, "train/loss") == list(range(1, 13))
    assert client.get_run(run_id).info.status == "FINISHED"


# ---- NaN -------------------------------------------------------------------------------------
def _sha(path: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(path.iterdir())}


def _set_frame(data: Path, fid: int, **values) -> None:
    f = data / "training" / f"episode_{fid:07d}.npz"
    with np.load(f) as z:
        arrays = {k: z[k] for k in z.files}
    arrays.update(values)
    np.savez(f, **arrays)


@pytest.mark.slow
def test_nan_in_a_copied_dataset_stops_the_run_naming_the_file_and_keeps_the_checkpoint(data, tmp_path, mlflow_uri):
    copy = tmp_path / "data"
    shutil.copytree(data, copy, ignore=shutil.ignore_patterns(".cache_*"))
    run_dir = tmp_path / "run"
    sets = ["train.checkpoint_every=3", f"tracking.uri={mlflow_uri}"]
    out = run(train_cmd(run_dir, copy, "train.max_steps=3", *sets))
    assert out.returncode == 0, out.stdout + out.stderr
    good = run_dir / "checkpoints" / "step_0000003"
    before = _sha(good)
    fid = 358482 + 45  # inside the first segment; the cache of the copy exists already
    _set_frame(copy, fid, rel_actions=np.r_[np.full(6, np.nan), 1.0])
    out = run(train_cmd(run_dir, copy, "train.max_steps=6", *sets, resume=True))
    assert out.returncode == 2
    assert f"episode_{fid:07d}.npz: key 'rel_actions' holds 6 non-finite values" in out.stderr
    assert _sha(good) == before and (run_dir / "checkpoints" / "LATEST").read_text().strip() == good.name
    assert sorted(p.name for p in (run_dir / "checkpoints").iterdir()) == ["LATEST", "step_0000003"]


@pytest.mark.slow
def test_a_non_finite_loss_stops_training_at_that_step_and_is_logged_as_nan(data, tmp_path, mlflow_uri):
    """Finite but absurd proprio (3e38) passes the readers and overflows in the network: the
    guard stops at exactly the step that first reads it, after saving nothing of that step."""
    import torch
    from mlflow.tracking import MlflowClient

    from platform.benchmarks import finalize
    from platform.config import load_config
    from platform.data import keys as K
    from platform.data.batching import PlayBatchSampler
    from platform.data.calvin import CalvinDataset

    copy = tmp_path / "data"
    shutil.copytree(data, copy, ignore=shutil.ignore_patterns(".cache_*"))
    cfg = finalize(load_config(CONFIG, [f"data.calvin.path={copy}", *TINY]))
    sampler = PlayBatchSampler(CalvinDataset(cfg.data.calvin), 4, 2, seed=cfg.seed)  # as train's
    read = [set(np.concatenate([sampler.batch(s)[p][K.FRAME_ID] for p in ("vis", "lang")]).tolist())
            for s in range(5)]
    bad = sorted(read[4] - set().union(*read[:4]))[0]  # first read by step 5 (batch index 4)
    _set_frame(copy, bad, robot_obs=np.full(15, 3e38))
    run_dir = tmp_path / "run"
    out = run(train_cmd(run_dir, copy, "train.max_steps=8", "train.checkpoint_every=2",
                        f"tracking.uri={mlflow_uri}"))
    assert out.returncode == 1, out.stdout + out.stderr
    assert "error: step 5: non-finite train/" in out.stderr and "training stopped" in out.stderr
    assert (run_dir / "checkpoints" / "LATEST").read_text().strip() == "step_0000004"
    assert not (run_dir / "checkpoints" / "step_0000005").exists()
    ema = torch.load(run_dir / "checkpoints" / "step_0000004" / "policy.pt", weights_only=True)["ema"]
    assert all(torch.isfinite(v).all() for v in ema.values() if v.is_floating_point())
    client = MlflowClient(mlflow_uri)
    run_id = (run_dir / "mlflow_run_id").read_text().strip()
    history = {m.step: m.value for m in client.get_metric_history(run_id, "train/loss")}
    assert sorted(history) == [1, 2, 3, 4, 5] and all(math.isfinite(history[s]) for s in range(1, 5))
    assert not math.isfinite(history[5])  # logged as such, not dropped
    assert client.get_run(run_id).info.status == "FAILED"


# ---- the tracking server goes down -----------------------------------------------------------
class Server:
    """A real `mlflow server` on 127.0.0.1 over one SQLite file, killed with SIGKILL."""

    def __init__(self, db: Path, art: Path, log: Path) -> None:
        self.db, self.art, self.log, self.port = db, art, log, free_port()
        self.uri = f"http://127.0.0.1:{self.port}"
        self.proc: subprocess.Popen | None = None

    def start(self) -> None:
        self.proc = subprocess.Popen(
            [str(Path(sys.executable).parent / "mlflow"), "server", "--backend-store-uri", f"sqlite:///{self.db}",
             "--artifacts-destination", str(self.art), "--host", "127.0.0.1", "--port", str(self.port),
             "--workers", "1"], stdout=open(self.log, "a"), stderr=subprocess.STDOUT, start_new_session=True)

    def up(self) -> bool:
        import urllib.request

        try:
            urllib.request.urlopen(self.uri + "/health", timeout=1).close()
            return True
        except OSError:
            return False

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)  # the CLI and its uvicorn worker
            self.proc.wait(30)


def _history(client, run_id: str, key: str) -> list[int]:
    return sorted(m.step for m in client.get_metric_history(run_id, key))


@pytest.mark.slow
def test_a_killed_tracking_server_costs_no_training_and_loses_no_metric(data, tmp_path, mlflow_uri):
    """Run A: the server is killed at step 6 and restarted while A trains; A finishes, and the
    server then holds every step of every metric exactly once. Run B (beside A): the server
    is gone for the rest of B; B finishes anyway, and `platform.replay` uploads it later."""
    from mlflow.tracking import MlflowClient

    server = Server(Path(mlflow_uri.removeprefix("sqlite:///")), tmp_path / "artifacts", tmp_path / "server.log")
    server.start()
    procs = []
    try:
        wait_for(server.up, 240, "the MLflow server to start")
        common = [f"tracking.uri={server.uri}", "tracking.retry_s=1", "tracking.http_timeout_s=5",
                  "tracking.http_max_retries=1", "train.checkpoint_every=10"]
        a_dir, b_dir = tmp_path / "a", tmp_path / "b"
        a = spawn(train_cmd(a_dir, data, "name=a", "train.max_steps=40", "tracking.flush_timeout_s=400",
                            *common), tmp_path / "a.log")
        b = spawn(train_cmd(b_dir, data, "name=b", "train.max_steps=25", "tracking.flush_timeout_s=2",
                            *common), tmp_path / "b.log")
        procs = [a, b]
        for p, d, log in ((a, a_dir, tmp_path / "a.log"), (b, b_dir, tmp_path / "b.log")):
            wait_for(lambda d=d: max((r["step"] for r in journal_steps(d)), default=0) >= 6, 400,
                     f"{d.name} to reach step 6", p, log)
        killed_at = time.time()
        server.kill()
        assert not server.up()
        b_rc = b.wait(600)  # B ends while the server is still down: it never comes back for B
        assert not server.up()
        server.start()  # back for A, which is still training or waiting to flush
        a_rc = a.wait(900)
        back_at = time.time()
        a_log, b_log = (tmp_path / "a.log").read_text(), (tmp_path / "b.log").read_text()
        assert a_rc == 0, a_log
        assert b_rc == 0, b_log
        wait_for(server.up, 240, "the restarted server")
        assert "unreachable" in a_log and "is back after" in a_log
        assert "python -m platform.replay" in b_log and "not synced" in b_log

        client = MlflowClient(server.uri)
        a_id = (a_dir / "mlflow_run_id").read_text().strip()
        a_records = journal_steps(a_dir)
        gaps = np.diff([r["ts"] for r in a_records if r["step"] <= 40]) / 1000
        during = [r for r in a_records if killed_at * 1000 <= r["ts"] <= back_at * 1000]
        print(f"[measured] {len(during)} steps of A logged while the server was down; slowest step "
              f"{gaps.max():.2f} s (median {np.median(gaps):.2f} s)")
        assert len(during) >= 3 and gaps.max() < 30.0
        for key in ("train/loss", "train/lr", "train/grad_norm"):
            assert _history(client, a_id, key) == list(range(1, 41)), key  # each step once
        run_a = client.get_run(a_id)
        assert run_a.info.status == "FINISHED"
        assert {x.path for x in client.list_artifacts(a_id, "checkpoint")} >= {"checkpoint/policy.pt"}

        b_id = (b_dir / "mlflow_run_id").read_text().strip()
        assert client.get_run(b_id).info.status == "RUNNING" and _history(client, b_id, "train/loss") != list(range(1, 26))
        assert (b_dir / "checkpoints" / "step_0000025" / "policy.pt").is_file()
        out = run([sys.executable, "-m", "platform.replay", str(b_dir)], timeout=300)
        assert out.returncode == 0, out.stdout + out.stderr
        assert "nothing left owed" in out.stdout
        assert _history(client, b_id, "train/loss") == list(range(1, 26))
        assert client.get_run(b_id).info.status == "FINISHED"
        assert {x.path for x in client.list_artifacts(b_id, "checkpoint")} >= {"checkpoint/policy.pt"}
        again = run([sys.executable, "-m", "platform.replay", str(b_dir)], timeout=300)
        assert again.returncode == 0 and "sent 0 metric records" in again.stdout
        assert _history(client, b_id, "train/loss") == list(range(1, 26))  # still once
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
        server.kill()
