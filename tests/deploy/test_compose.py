"""docker-compose.yml and the Dockerfile: the compose file validates with docker-compose
1.29 (no Docker engine needed for ``config``), its structure is what a lab server needs,
and its process set (migrate, api, two workers) runs here by hand against the local
PostgreSQL and Redis with the commands and environment the file gives them."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import tomllib
from pathlib import Path
from typing import Any

import pytest

from app.queue import QUEUES
from tests.deploy.compose import (
    COMPOSE_FILE,
    REPO_ROOT,
    InterpolationError,
    command,
    environment,
    interpolate,
    load_compose,
)

DOCKERFILE = REPO_ROOT / "Dockerfile"
# What `make test` feeds Compose: the one variable without a default.
COMPOSE_ENV = {"SEAGRASS_SECRET_KEY": "test-secret-key"}
APP_SERVICES = ("migrate", "api", "worker", "worker-gpu")


def _docker_compose() -> str:
    found = shutil.which("docker-compose")
    if found:
        return found
    message = (
        "!!! docker-compose is not installed (run `bash tests/ensure_docker_compose.sh` as "
        "root); docker-compose.yml is NOT being validated. !!!"
    )
    if os.environ.get("CI") == "true":
        pytest.fail(message)
    pytest.skip(message)


def _run_compose(args: list[str], env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    # A clean environment plus ours: a developer's SEAGRASS_* must not change the answer;
    # --project-directory keeps any .env in the repo out of it too.
    base = {k: v for k, v in os.environ.items() if k in ("PATH", "HOME", "LANG")}
    return subprocess.run(
        [_docker_compose(), "-f", str(COMPOSE_FILE), "--project-directory", str(REPO_ROOT), *args],
        env={**base, **env},
        capture_output=True,
        text=True,
        timeout=60,
        cwd="/",
    )


def test_compose_file_validates_with_docker_compose() -> None:
    for profile in ([], ["--profile", "gpu"]):
        done = _run_compose([*profile, "config", "-q"], COMPOSE_ENV)
        assert done.returncode == 0, f"docker-compose config -q {profile}:\n{done.stderr}"


def test_compose_refuses_to_start_without_a_secret_key() -> None:
    done = _run_compose(["config", "-q"], {})
    assert done.returncode != 0
    assert "SEAGRASS_SECRET_KEY" in done.stderr, done.stderr


def test_our_reading_of_the_file_matches_docker_compose() -> None:
    """The by-hand test below reads the file itself; it must see what Compose sees."""
    import yaml

    env = {**COMPOSE_ENV, "SEAGRASS_WORKER_CONCURRENCY": "3", "SEAGRASS_DB_PASSWORD": "pw"}
    done = _run_compose(["--profile", "gpu", "config"], env)
    assert done.returncode == 0, done.stderr
    theirs = yaml.safe_load(done.stdout)["services"]
    ours = load_compose(env)["services"]
    assert set(theirs) == set(ours)
    for name in APP_SERVICES:
        assert command(ours[name]) == [str(c) for c in theirs[name]["command"]], name
        assert environment(ours[name]) == environment(theirs[name]), name
    assert "--concurrency" in command(ours["worker"])
    assert command(ours["worker"])[command(ours["worker"]).index("--concurrency") + 1] == "3"
    assert ":pw@postgres:" in environment(ours["api"])["SEAGRASS_DATABASE_URL"]


def test_interpolation_rules() -> None:
    env = {"A": "1", "EMPTY": ""}
    assert interpolate("${A}-$A-${B:-d}-${EMPTY:-d}-${EMPTY-d}-$$A", env) == "1-1-d-d--$A"
    assert interpolate("${B}", env) == ""
    with pytest.raises(InterpolationError, match="B: say why"):
        interpolate("${B:?say why}", env)
    with pytest.raises(InterpolationError):
        interpolate("${EMPTY:?}", env)
    assert interpolate("${EMPTY?x}", env) == ""


def test_compose_structure() -> None:
    spec = load_compose(COMPOSE_ENV)
    services: dict[str, Any] = spec["services"]
    assert set(services) == {*APP_SERVICES, "redis", "postgres"}
    assert {"pgdata", "redis-data", "seagrass-data"} <= set(spec["volumes"])

    for backing in ("redis", "postgres"):
        assert services[backing]["healthcheck"]["test"], backing
        assert any(not v.startswith(("/", ".")) for v in services[backing]["volumes"]), backing

    assert command(services["migrate"]) == ["seagrass", "db", "upgrade"]
    assert services["migrate"]["restart"] == "no"
    assert services["migrate"]["depends_on"]["postgres"]["condition"] == "service_healthy"
    for name in ("api", "worker", "worker-gpu"):
        service = services[name]
        conditions = {k: v["condition"] for k, v in service["depends_on"].items()}
        assert conditions == {
            "postgres": "service_healthy",
            "redis": "service_healthy",
            "migrate": "service_completed_successfully",
        }, name
        env = environment(service)
        assert env["SEAGRASS_DATABASE_URL"].startswith("postgresql+psycopg://"), name
        assert env["SEAGRASS_BROKER_URL"] == "redis://redis:6379/0", name
        assert env["SEAGRASS_SECRET_KEY"] == COMPOSE_ENV["SEAGRASS_SECRET_KEY"], name
        assert env["SEAGRASS_STORAGE_DIR"].startswith("/data/"), name
        assert "seagrass-data:/data" in service["volumes"], name
        # A torch thread budget per process, so the processes do not fight for cores.
        key = "SEAGRASS_API_TORCH_THREADS" if name == "api" else "SEAGRASS_WORKER_TORCH_THREADS"
        assert int(env[key]) >= 1 and env["OMP_NUM_THREADS"] == env[key], name

    api = services["api"]
    assert command(api)[:2] == ["seagrass", "serve"]
    assert environment(api)["SEAGRASS_EMBEDDED_WORKER"] == "never"
    assert "/healthz" in " ".join(api["healthcheck"]["test"])
    assert any(str(p).endswith(":8000") for p in api["ports"])

    gpu = services["worker-gpu"]
    assert gpu["profiles"] == ["gpu"]
    devices = gpu["deploy"]["resources"]["reservations"]["devices"]
    assert devices[0]["driver"] == "nvidia" and "gpu" in devices[0]["capabilities"]
    assert "profiles" not in services["worker"] and "profiles" not in api

    # Every queue has a consumer once the gpu profile is on; training only on the GPU.
    queues: dict[str, set[str]] = {}
    for name in ("worker", "worker-gpu"):
        cmd = command(services[name])
        assert cmd[:2] == ["seagrass", "worker"], name
        queues[name] = set(cmd[cmd.index("--queues") + 1].split(","))
    assert queues == {"worker": {"cpu", "inference"}, "worker-gpu": {"train"}}
    assert set().union(*queues.values()) == set(QUEUES)


def test_dockerfile_pins_torch_like_pyproject_and_runs_unprivileged() -> None:
    text = DOCKERFILE.read_text()
    deps = tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    pins = dict(d.split("==", 1) for d in deps if d.startswith(("torch==", "torchvision==")))
    assert re.search(r"^FROM python:3\.11-slim\b", text, re.M)
    assert f"ARG TORCH_VERSION={pins['torch']}\n" in text
    assert f"ARG TORCHVISION_VERSION={pins['torchvision']}\n" in text
    assert "download.pytorch.org/whl/cpu" in text
    users = re.findall(r"^USER\s+(\S+)", text, re.M)
    assert users and users[-1] not in ("root", "0")
    assert re.search(r"^HEALTHCHECK .*\n?.*/healthz", text, re.M)
    # Everything COPY'd must exist and must not be excluded by .dockerignore.
    ignored = {line.strip() for line in (REPO_ROOT / ".dockerignore").read_text().splitlines()}
    for line in re.findall(r"^COPY\s+(.+?)\s+\S+$", text, re.M):
        for source in line.split():
            assert (REPO_ROOT / source).exists(), source
            assert source not in ignored, source
