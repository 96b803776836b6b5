"""The project's `platform/` package must keep the stdlib `platform` API fully working."""

import json
import pickle
import subprocess
import sys

import platform
from platform.paths import PROJECT_ROOT


def _stdlib(expr: str) -> str:
    # -I isolates from the project root, so this interpreter sees only the stdlib module.
    out = subprocess.run([sys.executable, "-I", "-c", f"import platform, json; print(json.dumps({expr}))"],
                         capture_output=True, text=True, check=True, cwd="/")
    return json.loads(out.stdout)


def test_project_package_is_the_one_imported():
    assert hasattr(platform, "__path__")
    assert str(PROJECT_ROOT) in platform.__path__[0]


def test_stdlib_calls_match_the_real_stdlib_module():
    assert platform.system() == _stdlib("platform.system()")
    assert platform.machine() == _stdlib("platform.machine()")
    assert platform.python_version() == _stdlib("platform.python_version()")
    assert platform.python_implementation() == _stdlib("platform.python_implementation()")
    assert list(platform.uname()) == _stdlib("list(platform.uname())")
    assert platform.platform() == _stdlib("platform.platform()")


def test_uname_pickles_round_trip():
    u = platform.uname()
    again = pickle.loads(pickle.dumps(u))
    assert again == u and again.system == platform.system()


def test_heavy_libraries_that_call_platform_import():
    code = ("import torch, lightning, mlflow, optuna, ray, ray.tune, uuid; "
            "import platform; print(platform.system(), uuid.uuid4().hex[:4])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=PROJECT_ROOT, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split()[0] == platform.system()


def test_ray_task_actor_and_tune_trainable_from_platform_modules_run(ray_local):
    from platform.cluster import check_cluster

    seen = check_cluster()
    assert seen["task"]["system"] == platform.system()
    assert seen["task"]["project_platform"] is True
    assert seen["actor"]["calls"] == 2
    assert seen["tune_scores"] == [2, 4]
