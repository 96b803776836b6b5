"""Shared fixtures: a local Ray cluster and an isolated, pre-migrated MLflow store."""

import os
import shutil
import tempfile
from pathlib import Path

import pytest

# torch.compile's kernel cache (default /tmp/torchinductor_<user>) is not keyed by the CPU
# dispatch that ATEN_CPU_CAPABILITY / ONEDNN_MAX_CPU_ISA / MKL_ENABLE_INSTRUCTIONS force: kernels
# cached by a run forced down to AVX2 aborted the interpreter when a run at the CPU's own
# AVX-512 loaded them (tests/test_fast_path.py, compiled networks). One cache per dispatch.
_DISPATCH = "-".join(os.environ.get(k, "native") for k in
                     ("ATEN_CPU_CAPABILITY", "ONEDNN_MAX_CPU_ISA", "MKL_ENABLE_INSTRUCTIONS"))
os.environ.setdefault("TORCHINDUCTOR_CACHE_DIR",
                      os.path.join(tempfile.gettempdir(), f"torchinductor_mdt_tests_{_DISPATCH}"))
os.environ.setdefault("MLFLOW_ENABLE_ASYNC_LOGGING", "false")
os.environ.setdefault("RAY_DEDUP_LOGS", "0")
os.environ.setdefault("TUNE_DISABLE_STRICT_METRIC_CHECKING", "1")

RAY_GROUP, END_TO_END_GROUP = "ray_session", "end_to_end"


def pytest_collection_modifyitems(config, items) -> None:
    """The suite runs on two pytest-xdist workers (`-n 2 --dist loadgroup`, pyproject.toml). The
    tests on the session's Ray cluster (`ray_local`) run on one worker, one after the other, as
    in a one-process run, and the other slow tests (subprocess trainings, MLflow servers,
    simulators) likewise on one worker; the two groups and the unit tests (models, data, stats)
    share the two workers. `-n 0` runs all in one process."""
    for item in items:
        if "ray_local" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.xdist_group(RAY_GROUP))
        elif item.get_closest_marker("slow"):
            item.add_marker(pytest.mark.xdist_group(END_TO_END_GROUP))


@pytest.fixture(scope="module")
def torch_one_thread():
    """Tiny tensors: one intra-op thread is faster and immune to oversubscription on shared cores."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="session")
def ray_local():
    """One local Ray for the whole session (starting one costs ~5 s)."""
    import ray

    from platform.cluster import init_ray

    init_ray(num_cpus=2)
    yield ray
    ray.shutdown()


@pytest.fixture(scope="session")
def _migrated_mlflow_db(tmp_path_factory) -> Path:
    """Create and migrate one SQLite MLflow store per session; tests get copies."""
    from platform.tracking import Tracker

    path = tmp_path_factory.mktemp("mlflow_template") / "mlflow.db"
    Tracker(f"sqlite:///{path}", "template")
    return path


@pytest.fixture
def mlflow_uri(tmp_path, _migrated_mlflow_db) -> str:
    """A fresh MLflow store for one test (a copy of the migrated template)."""
    path = tmp_path / "mlflow.db"
    shutil.copy(_migrated_mlflow_db, path)
    return f"sqlite:///{path}"
