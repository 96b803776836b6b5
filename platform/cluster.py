"""Starting or joining Ray so that workers can import this project's `platform` package.

Ray workers import the stdlib `platform` before any project code, so a task defined in
`platform.*` only unpickles if the worker has the repo on its path (docs/environment.md, "Ray workers need the project on PYTHONPATH").
"""

from __future__ import annotations

import os

from platform.paths import PROJECT_ROOT

# Kept out of the package Ray uploads to remote nodes. gitignore syntax: the leading "/"
# anchors at the repo root; a bare "data" would also drop the package `platform/data/`.
UPLOAD_EXCLUDES = ["/.venv", "/data", "/runs", "/mlflow.db", "/mlartifacts", "/mlruns", ".git",
                   "*.npz", "__pycache__"]


def runtime_env(address: str | None = None) -> dict:
    """The runtime_env every Ray job of this project uses."""
    env_vars = {"PYTHONPATH": str(PROJECT_ROOT), "PYTHONWARNINGS": "ignore::DeprecationWarning"}
    if address and address not in ("local", "auto"):
        # A remote cluster: ship the checkout itself; its root becomes the workers' cwd.
        return {"working_dir": str(PROJECT_ROOT), "excludes": UPLOAD_EXCLUDES,
                "env_vars": {"PYTHONWARNINGS": env_vars["PYTHONWARNINGS"]}}
    return {"env_vars": env_vars}


def init_ray(address: str | None = None, num_cpus: int | None = None) -> None:
    """Start a local Ray (or join `address`, or RAY_ADDRESS) unless already initialised."""
    import ray

    if ray.is_initialized():
        return
    # Keep every trial's progress line instead of "[repeated 3x across cluster]".
    os.environ.setdefault("RAY_DEDUP_LOGS", "0")
    address = address or os.environ.get("RAY_ADDRESS")
    kwargs: dict = {"runtime_env": runtime_env(address), "include_dashboard": False,
                    "log_to_driver": True, "configure_logging": False}
    if address:
        kwargs["address"] = address
    else:
        kwargs["num_cpus"] = num_cpus or os.cpu_count()
    ray.init(**kwargs)


def node_info() -> dict:
    """Where this code runs: host, OS, Python and whether `platform` is the project's package."""
    import socket
    import sys

    import platform as plat

    return {
        "host": socket.gethostname(),
        "system": plat.system(),
        "python": plat.python_version(),
        "uname": plat.uname(),
        "project_platform": hasattr(plat, "__path__"),
        "executable": sys.executable,
    }


class NodeProbe:
    """A minimal actor for `check_cluster`: keeps state across calls."""

    def __init__(self) -> None:
        self.calls = 0

    def info(self) -> dict:
        """node_info() plus a call counter."""
        self.calls += 1
        return {**node_info(), "calls": self.calls}


def probe_trainable(config: dict) -> None:
    """A Tune function trainable that reports node_info (used by `check_cluster`)."""
    from ray import tune

    info = node_info()
    tune.report({"score": config["x"] * 2, "system": info["system"],
                 "project_platform": info["project_platform"]})


def check_cluster(address: str | None = None) -> dict:
    """Run a task, an actor and a Tune trial defined in this module; return what they saw."""
    import tempfile

    import ray
    from ray import tune

    init_ray(address)
    task = ray.get(ray.remote(node_info).remote())
    actor = ray.remote(NodeProbe).remote()
    ray.get(actor.info.remote())
    actor_info = ray.get(actor.info.remote())
    ray.kill(actor)
    with tempfile.TemporaryDirectory() as tmp:
        grid = tune.Tuner(
            probe_trainable,
            param_space={"x": tune.grid_search([1, 2])},
            run_config=tune.RunConfig(storage_path=tmp, name="check", verbose=0),
        ).fit()
        scores = sorted(r.metrics["score"] for r in grid)
    return {"task": task, "actor": actor_info, "tune_scores": scores}


if __name__ == "__main__":
    import json

    print(json.dumps(check_cluster(), indent=1, default=str))
