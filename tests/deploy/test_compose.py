"""docker-compose.yml and the Dockerfile: the compose file validates with docker-compose
1.29 (no Docker engine needed for ``config``), its structure is what a lab server needs,
and its process set (migrate, api, two workers) runs here by hand against the local
PostgreSQL and Redis with the commands and environment the file gives them."""

from __future__ import annotations

import contextlib
import functools
import os
import re
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import time
import tomllib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from app.auth.deps import CSRF_COOKIE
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
# What a lab's .env adds for the s3 profile.
S3_ENV = {
    "SEAGRASS_STORAGE_URL": "s3://seagrass/files",
    "SEAGRASS_S3_ACCESS_KEY": "seagrass",
    "SEAGRASS_S3_SECRET_KEY": "a-long-minio-secret",
}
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
    for profile in ([], ["--profile", "gpu"], ["--profile", "s3"]):
        done = _run_compose([*profile, "config", "-q"], {**COMPOSE_ENV, **S3_ENV})
        assert done.returncode == 0, f"docker-compose config -q {profile}:\n{done.stderr}"
    done = _run_compose(["config", "-q"], {**COMPOSE_ENV, "COMPOSE_PROFILES": "s3,gpu"})
    assert done.returncode == 0, done.stderr


def test_s3_profile_points_api_and_workers_at_the_bucket() -> None:
    import yaml

    done = _run_compose(["--profile", "s3", "config"], {**COMPOSE_ENV, **S3_ENV})
    assert done.returncode == 0, done.stderr
    services = yaml.safe_load(done.stdout)["services"]
    assert {"minio", "minio-bucket"} <= set(services)
    for name in ("api", "worker"):
        env = environment(services[name])
        assert env["SEAGRASS_STORAGE_URL"] == S3_ENV["SEAGRASS_STORAGE_URL"], name
        assert env["SEAGRASS_S3_ENDPOINT_URL"] == "http://minio:9000", name
        assert env["AWS_ACCESS_KEY_ID"] == S3_ENV["SEAGRASS_S3_ACCESS_KEY"], name
        assert env["AWS_SECRET_ACCESS_KEY"] == S3_ENV["SEAGRASS_S3_SECRET_KEY"], name
    minio = environment(services["minio"])
    assert minio["MINIO_ROOT_USER"] == S3_ENV["SEAGRASS_S3_ACCESS_KEY"]
    assert minio["MINIO_ROOT_PASSWORD"] == S3_ENV["SEAGRASS_S3_SECRET_KEY"]
    bucket = services["minio-bucket"]
    assert bucket["depends_on"]["minio"]["condition"] == "service_healthy"
    assert environment(bucket)["SEAGRASS_STORAGE_URL"] == S3_ENV["SEAGRASS_STORAGE_URL"]
    # The bucket comes from the storage URL (one setting), by the same reading as the app.
    script = str(bucket["command"][0]).replace("$$", "$")
    made = subprocess.run(
        ["sh", "-c", script.replace("mc mb", "echo")],
        env={"SEAGRASS_STORAGE_URL": S3_ENV["SEAGRASS_STORAGE_URL"], "PATH": "/usr/bin:/bin"},
        capture_output=True,
        text=True,
    )
    assert made.returncode == 0 and made.stdout.split() == ["--ignore-existing", "store/seagrass"]
    # Without the settings nothing points at a bucket: files stay on the volume.
    done = _run_compose(["config"], COMPOSE_ENV)
    services = yaml.safe_load(done.stdout)["services"]
    for name in ("api", "worker", "worker-gpu"):
        assert environment(services[name])["SEAGRASS_STORAGE_URL"] == "", name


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
    assert set(services) == {*APP_SERVICES, "redis", "postgres", "minio", "minio-bucket"}
    assert {"pgdata", "redis-data", "seagrass-data", "minio-data"} <= set(spec["volumes"])
    assert services["minio"]["profiles"] == services["minio-bucket"]["profiles"] == ["s3"]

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
    assert "--no-migrate" in command(api)  # the migrate service upgrades, once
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


# ---------------------------------------------------------------------------------------
# The compose process set, by hand: PostgreSQL and Redis are the local servers, the
# app services are subprocesses of this test with the file's commands and environment.

DEPLOY_REDIS_DB = 9  # dedicated: other suites use 11, 12 and 15
USER_EMAIL = "deploy-user@example.org"
USER_PASSWORD = "deploy-meadow-2024"
SEAGRASS_BIN = Path(sys.executable).with_name("seagrass")


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


@dataclass
class LocalHosts:
    """Where the compose hostnames point here, and where the named volumes live."""

    database_url: str
    broker_url: str
    volumes: dict[str, Path]
    port: int

    def service_env(self, service: dict[str, Any]) -> dict[str, str]:
        env = environment(service)
        env["SEAGRASS_DATABASE_URL"] = self.database_url
        env["SEAGRASS_BROKER_URL"] = self.broker_url
        mounts = dict(reversed(m.split(":")[:2]) for m in service.get("volumes", []))
        for key, value in env.items():
            for target, volume in mounts.items():
                if value == target or value.startswith(target + "/"):
                    env[key] = str(self.volumes[volume]) + value[len(target) :]
        if "SEAGRASS_PUBLIC_URL" in env:
            env["SEAGRASS_PUBLIC_URL"] = f"http://127.0.0.1:{self.port}"
        base = {k: v for k, v in os.environ.items() if not k.startswith("SEAGRASS_")}
        return {**base, **env}

    def argv(self, service: dict[str, Any]) -> list[str]:
        argv = command(service)
        assert argv[0] == "seagrass", argv
        argv[0] = str(SEAGRASS_BIN)
        if "--host" in argv:
            argv[argv.index("--host") + 1] = "127.0.0.1"
        if "--port" in argv:
            argv[argv.index("--port") + 1] = str(self.port)
        return argv


@dataclass
class Proc:
    name: str
    process: subprocess.Popen[Any]
    log: Path

    def text(self) -> str:
        return self.log.read_text(errors="replace") if self.log.exists() else ""

    def terminate(self) -> None:
        """What ``docker compose stop`` does: SIGTERM to the service's main process."""
        if self.process.poll() is None:
            self.process.terminate()

    def finish(self, deadline: float) -> None:
        """Wait for the warm shutdown until ``deadline``, then kill the whole group."""
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.process.wait(timeout=max(0.1, deadline - time.monotonic()))
        # Prefork children share the group; none may outlive the test.
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.process.pid, signal.SIGKILL)
        self.process.wait(timeout=10)


def _stop_all(procs: list[Proc], grace_s: float = 10.0) -> None:
    for proc in procs:
        proc.terminate()
    deadline = time.monotonic() + grace_s
    for proc in procs:
        proc.finish(deadline)


@pytest.fixture
def fresh_database(postgres_url: str) -> Iterator[str]:
    import psycopg
    from sqlalchemy.engine import make_url

    url = make_url(postgres_url)
    name = f"seagrass_deploy_{os.getpid()}_{secrets.token_hex(3)}"
    admin = url.set(drivername="postgresql").render_as_string(hide_password=False)
    with psycopg.connect(admin, autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    try:
        yield url.set(database=name).render_as_string(hide_password=False)
    finally:
        with psycopg.connect(admin, autocommit=True) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


@pytest.fixture
def deploy_redis_url(redis_url: str) -> Iterator[str]:
    import redis

    url = f"{redis_url.rsplit('/', 1)[0]}/{DEPLOY_REDIS_DB}"
    client = redis.Redis.from_url(url)
    client.flushdb()
    try:
        yield url
    finally:
        client.flushdb()
        client.close()


def _start(name: str, argv: list[str], env: dict[str, str], root: Path) -> Proc:
    log = root / f"{name}.log"
    process = subprocess.Popen(
        argv,
        env=env,
        cwd=root,  # no .env of a developer's checkout applies
        stdout=log.open("wb"),
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    return Proc(name, process, log)


def _wait(what: str, check: Callable[[], bool], procs: list[Proc], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if check():
            return
        for proc in procs:
            if proc.process.poll() is not None:
                raise AssertionError(f"{proc.name} exited early:\n{proc.text()[-3000:]}")
        time.sleep(0.2)
    logs = "\n".join(f"--- {p.name}\n{p.text()[-2000:]}" for p in procs)
    raise AssertionError(f"{what} not within {timeout_s}s\n{logs}")


def _is_ready(worker: Proc) -> bool:
    return "ready." in worker.text()


def _ran_on(job: dict[str, Any], right: Proc, wrong: Proc) -> None:
    """The job's task was executed by ``right`` (its Celery log names the task)."""
    task = f"Task seagrass.{job['kind']}["
    assert task in right.text(), f"{job['kind']} not run by {right.name}:\n{right.text()[-2000:]}"
    assert task not in wrong.text(), f"{job['kind']} ran on {wrong.name}"


def _tiny_survey(folder: Path) -> list[tuple[str, bytes, str]]:
    from ml.synthetic import make_survey

    survey = make_survey(folder, images=4, seed=3, rows=2, cols=3, cell_size=(32, 32))
    return [
        (Path(key).name, (survey.root / key).read_bytes(), key.split("/")[-2])
        for key in survey.image_keys
    ]


@pytest.mark.postgres
@pytest.mark.redis
@pytest.mark.slow
@pytest.mark.timeout(180)
def test_compose_process_set_runs_by_hand(
    tmp_path: Path, fresh_database: str, deploy_redis_url: str
) -> None:
    import httpx

    # One torch thread per process on this shared machine: the file's variables at work.
    spec = load_compose(
        {
            **COMPOSE_ENV,
            "SEAGRASS_API_TORCH_THREADS": "1",
            "SEAGRASS_WORKER_TORCH_THREADS": "1",
            "SEAGRASS_GPU_WORKER_TORCH_THREADS": "1",
            "SEAGRASS_WORKER_CONCURRENCY": "1",
        }
    )
    services = spec["services"]
    hosts = LocalHosts(
        database_url=fresh_database,
        broker_url=deploy_redis_url,
        volumes={name: tmp_path / "volumes" / name for name in spec["volumes"]},
        port=_free_port(),
    )
    for folder in hosts.volumes.values():
        folder.mkdir(parents=True)
    run_root = tmp_path / "run"
    run_root.mkdir()
    procs: list[Proc] = []  # the long-running services, watched while waiting
    extras: list[Proc] = []
    try:
        t0 = time.monotonic()
        # migrate: once, to completion, before anything else (service_completed_successfully).
        migrate = subprocess.run(
            hosts.argv(services["migrate"]),
            env=hosts.service_env(services["migrate"]),
            cwd=run_root,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert migrate.returncode == 0, migrate.stdout + migrate.stderr
        assert "up to date" in migrate.stdout, migrate.stdout
        print(f"migrated in {time.monotonic() - t0:.1f}s")

        for name in ("api", "worker", "worker-gpu"):
            env = hosts.service_env(services[name])
            procs.append(_start(name, hosts.argv(services[name]), env, run_root))
        api, cpu_worker, gpu_worker = procs
        base = f"http://127.0.0.1:{hosts.port}"

        def healthy() -> bool:
            try:
                return httpx.get(f"{base}/healthz", timeout=1.0).status_code == 200
            except httpx.HTTPError:
                return False

        started = time.monotonic()
        _wait("api /healthz", healthy, procs, 60)
        for worker in (cpu_worker, gpu_worker):
            _wait(f"{worker.name} ready", functools.partial(_is_ready, worker), procs, 60)
        assert "Started a worker" not in api.text(), "the api started an embedded worker"
        # More accounts, as the README says: `docker compose run --rm api seagrass create-user`.
        created = subprocess.Popen(
            [str(SEAGRASS_BIN), "create-user", "--email", USER_EMAIL, "--password-stdin"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            env=hosts.service_env(services["api"]),
            cwd=run_root,
            text=True,
            start_new_session=True,
        )
        extras.append(Proc("create-user", created, run_root / "create-user.none"))
        assert created.stdin is not None
        created.stdin.write(USER_PASSWORD + "\n")
        created.stdin.close()

        print(f"process set up in {time.monotonic() - started:.1f}s")
        with httpx.Client(base_url=f"{base}/api/v1", timeout=30.0) as http:
            # First start on an empty database: the api made an admin and printed a
            # one-time login link (README: `docker compose logs api`).
            link = re.search(r"Log in once with this link \(it works one time\): (\S+)", api.text())
            assert link, api.text()[-2000:]
            assert link.group(1).startswith(base + "/"), link.group(1)
            landed = http.get(link.group(1), follow_redirects=False)
            assert landed.status_code == 303, landed.text
            token = http.post(
                "/auth/tokens",
                json={"name": "deploy-test"},
                headers={"X-CSRF-Token": http.cookies[CSRF_COOKIE]},
            )
            assert token.status_code == 201, token.text
            http.cookies.clear()
            http.headers["Authorization"] = f"Bearer {token.json()['token']}"

            project = http.post(
                "/projects", json={"name": "Deploy", "grid_rows": 2, "grid_cols": 3}
            )
            assert project.status_code == 201, project.text
            pid = project.json()["id"]
            survey = _tiny_survey(tmp_path / "survey")
            upload = http.post(
                f"/projects/{pid}/images",
                files=[("files", (name, data, "image/png")) for name, data, _ in survey],
            )
            assert upload.status_code == 200, upload.text
            ids = [f["image_id"] for f in upload.json()["files"]]
            assert [f["status"] for f in upload.json()["files"]] == ["stored"] * len(survey)
            labels = http.post(
                f"/projects/{pid}/image-labels",
                json={
                    "items": [
                        {"image_id": i, "label": tag}
                        for i, (_, _, tag) in zip(ids, survey, strict=True)
                    ]
                },
            )
            assert labels.status_code == 200, labels.text

            def run_job(kind: str, params: dict[str, Any]) -> dict[str, Any]:
                sent = http.post(f"/projects/{pid}/jobs", json={"kind": kind, "params": params})
                # 409: the identical job is already queued (the first model's own
                # prediction refresh); follow that one.
                assert sent.status_code in (202, 409), sent.text
                body = sent.json()
                job_id = body["id"] if sent.status_code == 202 else body["existing_job"]["id"]
                box: dict[str, Any] = {}

                def finished() -> bool:
                    box.update(http.get(f"/projects/{pid}/jobs/{job_id}").json())
                    return box["state"] in ("succeeded", "failed", "cancelled")

                begun = time.monotonic()
                _wait(f"{kind} job", finished, procs, 60)
                print(f"{kind} job: {time.monotonic() - begun:.1f}s")
                assert box["state"] == "succeeded", f"{kind}: {box.get('error')}"
                return box

            # train queue -> worker-gpu (on CPU here); inference and cpu queues -> worker.
            trained = run_job(
                "train_seafeats", {"epochs": 1, "patch_size": 32, "batch_size": 6, "init": "random"}
            )
            _ran_on(trained, gpu_worker, cpu_worker)
            versions = http.get(f"/projects/{pid}/models").json()
            assert [v["kind"] for v in versions] == ["seafeats"], versions
            predicted = run_job("predict", {"model_version_id": versions[0]["id"]})
            _ran_on(predicted, cpu_worker, gpu_worker)
            cells = http.get(f"/projects/{pid}/images/{ids[0]}/predictions").json()
            assert cells and cells[0]["model_version_id"] == versions[0]["id"], cells
            exported = run_job("export", {"format": "cells"})
            _ran_on(exported, cpu_worker, gpu_worker)

            out = created.stdout.read() if created.stdout else ""
            assert created.wait(timeout=60) == 0, out
            http.headers.pop("Authorization")
            login = http.post("/auth/login", json={"email": USER_EMAIL, "password": USER_PASSWORD})
            assert login.status_code == 200, login.text

        # Files went to the shared volume, the only place the services share.
        files = hosts.volumes["seagrass-data"]
        assert sum(1 for p in files.rglob("*") if p.is_file()) >= len(survey) + 1
    finally:
        stopping = time.monotonic()
        _stop_all([*extras, *procs])
        print(f"stopped in {time.monotonic() - stopping:.1f}s")
    # A warm shutdown, not the kill: each main process exited on its SIGTERM.
    for proc in procs:
        assert proc.process.returncode in (0, -signal.SIGTERM), (proc.name, proc.process.returncode)
