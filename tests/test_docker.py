"""The Docker deployment files: compose structure always; `docker compose config` where available."""

import os
import re
import shutil
import subprocess

import pytest
import yaml

from platform.paths import PROJECT_ROOT

DOCKER = PROJECT_ROOT / "docker"


def _compose() -> dict:
    return yaml.safe_load((DOCKER / "compose.yaml").read_text())


def test_compose_has_the_lab_services_with_localhost_binds_and_volumes():
    services = _compose()["services"]
    assert {"postgres", "mlflow", "ray-head", "ray-worker", "scheduler"} <= set(services)
    mlflow = services["mlflow"]
    assert mlflow["command"] == ["mlflow"] and "postgres" in mlflow["depends_on"]
    assert any("mlartifacts:/mlartifacts" in v for v in mlflow["volumes"])
    for port in services["mlflow"]["ports"]:
        assert port.startswith("${MLFLOW_BIND_ADDRESS:-127.0.0.1}:"), port
    assert "replicas" in services["ray-worker"]["deploy"]
    assert "pgdata" in _compose()["volumes"]
    entry = (DOCKER / "entrypoint.sh").read_text()
    assert "postgresql+psycopg2://" in entry and "--artifacts-destination /mlartifacts" in entry
    for role in ("mlflow)", "ray-head)", "ray-worker)", "scheduler)"):
        assert role in entry


def test_rays_ports_are_published_apart_from_mlflows_and_only_on_localhost_by_default():
    services = _compose()["services"]
    published = {name: svc.get("ports", []) for name, svc in services.items()}
    ray_ports = published.pop("ray-head")
    # the client port and the dashboard (its job submission runs any code, without a login)
    assert {p.rsplit(":", 1)[-1] for p in ray_ports} == {"10001", "8265"}
    for port in ray_ports:
        assert port.startswith("${RAY_BIND_ADDRESS:-127.0.0.1}:"), port
    for name, ports in published.items():  # no other service publishes Ray's ports, or shares a bind
        for port in ports:
            assert not port.endswith((":10001", ":8265")) and "RAY_BIND_ADDRESS" not in port, (name, port)
    assert "${BIND_ADDRESS" not in (DOCKER / "compose.yaml").read_text()  # one bind for both: gone
    example = (DOCKER / ".env.example").read_text()
    assert "MLFLOW_BIND_ADDRESS=127.0.0.1" in example and "RAY_BIND_ADDRESS=127.0.0.1" in example


def test_images_and_python_packages_are_pinned():
    compose = (DOCKER / "compose.yaml").read_text()
    for image in re.findall(r"image:\s*(\S+)", compose):
        assert ":" in image.split("}")[-1] or image.startswith("${"), image
    assert "postgres:16" in compose
    for dockerfile in ("Dockerfile", "Dockerfile.cuda"):
        text = (DOCKER / dockerfile).read_text()
        base = re.search(r"^FROM\s+(\S+)", text, re.M)[1]
        assert re.search(r":\d", base), f"{dockerfile}: unpinned base image {base}"
        assert "TORCH_VERSION=2.13.0" in text
    for line in (DOCKER / "requirements.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            assert "==" in line, f"docker/requirements.txt: unpinned {line!r}"


def _compose_cli() -> list[str] | None:
    if shutil.which("docker"):
        probe = subprocess.run(["docker", "compose", "version"], capture_output=True, text=True)
        if probe.returncode == 0:
            return ["docker", "compose"]
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    return None


def test_docker_compose_config_validates():
    cli = _compose_cli()
    if cli is None:
        pytest.skip("neither `docker compose` nor `docker-compose` is installed")
    env = {**os.environ, "POSTGRES_PASSWORD": "s3cret-for-the-test"}
    out = subprocess.run(cli + ["-f", str(DOCKER / "compose.yaml"), "config"], capture_output=True,
                         text=True, cwd=PROJECT_ROOT, timeout=120, env=env)
    assert out.returncode == 0, out.stderr
    resolved = yaml.safe_load(out.stdout)
    assert resolved["services"]["postgres"]["environment"]["POSTGRES_PASSWORD"] == "s3cret-for-the-test"
    assert resolved["services"]["mlflow"]["ports"]
    assert "127.0.0.1" in str(resolved["services"]["mlflow"]["ports"][0])
    # opening MLflow to the network leaves Ray's ports on localhost
    out = subprocess.run(cli + ["-f", str(DOCKER / "compose.yaml"), "config"], capture_output=True, text=True,
                         cwd=PROJECT_ROOT, timeout=120, env={**env, "MLFLOW_BIND_ADDRESS": "0.0.0.0"})
    assert out.returncode == 0, out.stderr
    resolved = yaml.safe_load(out.stdout)
    assert "0.0.0.0" in str(resolved["services"]["mlflow"]["ports"][0])
    ray_ports = [str(p) for p in resolved["services"]["ray-head"]["ports"]]  # strings or dicts
    assert len(ray_ports) == 2 and all("127.0.0.1" in p and "0.0.0.0" not in p for p in ray_ports), ray_ports


def test_compose_has_no_fallback_password_and_refuses_to_start_without_one():
    compose = (DOCKER / "compose.yaml").read_text()
    assert "change-me" not in compose and "change-me" not in (DOCKER / ".env.example").read_text()
    assert compose.count("${POSTGRES_PASSWORD:?") == 2  # postgres and mlflow
    cli = _compose_cli()
    if cli is None:
        pytest.skip("neither `docker compose` nor `docker-compose` is installed")
    env = {k: v for k, v in os.environ.items() if k != "POSTGRES_PASSWORD"}
    out = subprocess.run(cli + ["-f", str(DOCKER / "compose.yaml"), "config"], capture_output=True,
                         text=True, cwd=PROJECT_ROOT, timeout=120, env=env)
    assert out.returncode != 0 and "set POSTGRES_PASSWORD" in out.stderr
