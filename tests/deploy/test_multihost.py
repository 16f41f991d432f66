"""Four hosts that share no file system, in network namespaces this test makes: A runs
the API, B a worker on the ``train`` queue, C a worker on ``inference`` and ``cpu``, D
Redis, PostgreSQL (a private cluster) and an S3 server. A tagged survey is uploaded
through A, trained on B, predicted on C and exported through A; then B's worker is
killed with SIGKILL mid-training, and the job must end failed or be re-delivered and
finish, with no partial bundle in the bucket.

Each host has its own folder (working directory, HOME, TMPDIR, storage_dir): every
byte a worker reads or writes beyond its scratch space goes through the bucket. Needs
root and ``ip netns``: skipped loudly elsewhere, failing under CI=true.
"""

from __future__ import annotations

import csv
import hashlib
import io
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import pytest

from ml.synthetic import make_survey
from tests.app.helpers import multipart, multipart_headers
from tests.deploy import netns
from tests.support.s3server import ACCESS_KEY, REGION, SECRET_KEY, client_for, server_argv

pytestmark = [pytest.mark.slow, pytest.mark.timeout(420)]

REPO_ROOT = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent
ROWS, COLS = 2, 3
CLASSES = ["Background", "Ferny", "Rounded", "Strappy"]
IMAGES = 6
TRAIN = {"epochs": 2, "patch_size": 32, "batch_size": 6, "init": "random"}
# Long enough to be killed in the middle, short enough to finish if re-delivered.
KILLED_TRAIN = {"epochs": 60, "patch_size": 32, "batch_size": 1, "init": "random"}
FINISHED = ("succeeded", "failed", "cancelled")
BUCKET = "seagrass-lab"
PREFIX = "survey-files"
API_PORT, REDIS_PORT, PG_PORT, S3_PORT = 8000, 6379, 5432, 9000


def _require_namespaces() -> None:
    reason = netns.unavailable_reason()
    if reason is None:
        return
    message = f"!!! multi-host test NOT run: network namespaces unavailable ({reason}) !!!"
    if os.environ.get("CI") == "true":
        pytest.fail(message)
    pytest.skip(message)


@dataclass
class Cluster:
    hosts: dict[str, netns.Host]
    folders: dict[str, Path]
    env: dict[str, str]
    a: netns.InHost
    processes: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)
    logs: dict[str, Path] = field(default_factory=dict)

    def start(self, name: str, host: str, command: list[str], **extra: str) -> None:
        folder = self.folders[host]
        log = folder / f"{name}.log"
        env = {**self.env, **extra, "HOME": str(folder), "TMPDIR": str(folder / "tmp")}
        with log.open("ab") as out:
            self.processes[name] = subprocess.Popen(
                self.hosts[host].argv(command),
                cwd=folder,
                env=env,
                stdout=out,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        self.logs[name] = log

    def run(self, host: str, command: list[str], stdin: str = "") -> str:
        folder = self.folders[host]
        env = {**self.env, "HOME": str(folder), "TMPDIR": str(folder / "tmp")}
        done = subprocess.run(
            self.hosts[host].argv(command),
            cwd=folder,
            env=env,
            input=stdin,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert done.returncode == 0, f"{command} on {host} failed:\n{done.stdout}\n{done.stderr}"
        return done.stdout

    def kill(self, name: str) -> None:
        process = self.processes[name]
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
        process.wait(timeout=20)

    def stop_all(self) -> None:
        for process in self.processes.values():
            if process.poll() is None:
                with _suppress_lookup():
                    os.killpg(process.pid, signal.SIGTERM)
        for name, process in self.processes.items():
            try:
                process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.kill(name)

    def ran_in(self, job: dict[str, Any], name: str) -> bool:
        """Whether ``job`` ran in process ``name`` or one of its pool processes (the
        hosts share one hostname, so the worker field's pid tells them apart)."""
        pid = int(str(job["worker"]).rsplit(":", 1)[1])
        main = self.processes[name].pid
        if pid == main:
            return True
        status = Path(f"/proc/{pid}/status").read_text()
        return f"PPid:\t{main}\n" in status

    def tail(self, name: str) -> str:
        return self.logs[name].read_text(errors="replace")[-3000:]

    def wait_port(self, address: str, port: int, name: str, timeout_s: float = 60.0) -> None:
        def probe() -> bool:
            try:
                with socket.create_connection((address, port), timeout=1):
                    return True
            except OSError:
                return False

        deadline = time.monotonic() + timeout_s
        while not self.a(probe):
            process = self.processes.get(name)
            if process is not None and process.poll() is not None:
                raise AssertionError(f"{name} exited:\n{self.tail(name)}")
            assert time.monotonic() < deadline, f"{name} not up:\n{self.tail(name)}"
            time.sleep(0.2)


class _suppress_lookup:
    def __enter__(self) -> None:
        return None

    def __exit__(self, kind: object, *rest: object) -> bool:
        return kind is ProcessLookupError


def _postgres_bin() -> Path:
    found = sorted(Path("/usr/lib/postgresql").glob("*/bin/postgres"))
    if not found:
        pytest.fail("no PostgreSQL server binaries under /usr/lib/postgresql/*/bin")
    return found[-1].parent


def _start_host_d(cluster: Cluster, pg_root: Path) -> str:
    """Redis, a private PostgreSQL cluster and the S3 server, all on host D."""
    d = cluster.hosts["d"].address
    cluster.start(
        "redis", "d",
        ["redis-server", "--bind", d, "--port", str(REDIS_PORT), "--protected-mode", "no",
         "--save", "", "--appendonly", "no", "--dir", str(cluster.folders["d"])],
    )  # fmt: skip
    pg_bin = _postgres_bin()
    as_postgres = ["setpriv", "--reuid=postgres", "--regid=postgres", "--init-groups", "--"]
    data = pg_root / "data"
    subprocess.run(
        [*as_postgres, str(pg_bin / "initdb"), "-D", str(data), "-A", "trust", "-U", "postgres",
         "--no-sync", "-E", "UTF8"],
        check=True, capture_output=True,
    )  # fmt: skip
    with (data / "pg_hba.conf").open("a") as hba:
        hba.write(f"host all all {netns.SUBNET}.0/24 trust\n")
    cluster.start(
        "postgres", "d",
        [*as_postgres, str(pg_bin / "postgres"), "-D", str(data), "-c", f"listen_addresses={d}",
         "-c", f"port={PG_PORT}", "-c", f"unix_socket_directories={pg_root}",
         "-c", "fsync=off", "-c", "synchronous_commit=off", "-c", "full_page_writes=off"],
    )  # fmt: skip
    cluster.start("s3", "d", server_argv(d, S3_PORT))
    for name, port in (("redis", REDIS_PORT), ("postgres", PG_PORT), ("s3", S3_PORT)):
        cluster.wait_port(d, port, name)
    endpoint = f"http://{d}:{S3_PORT}"
    cluster.a(lambda: client_for(endpoint).create_bucket(Bucket=BUCKET))
    return endpoint


def _app_env(d: str, endpoint: str) -> dict[str, str]:
    env = {
        k: v
        for k, v in os.environ.items()
        if not k.startswith(("SEAGRASS_", "AWS_")) and k not in ("HOME", "TMPDIR")
    }
    env.update(
        SEAGRASS_DATABASE_URL=f"postgresql+psycopg://postgres@{d}:{PG_PORT}/postgres",
        SEAGRASS_BROKER_URL=f"redis://{d}:{REDIS_PORT}/0",
        SEAGRASS_STORAGE_URL=f"s3://{BUCKET}/{PREFIX}",
        SEAGRASS_S3_ENDPOINT_URL=endpoint,
        SEAGRASS_S3_REGION=REGION,
        # Credentials the usual AWS way, as a lab's IT would hand them out.
        AWS_ACCESS_KEY_ID=ACCESS_KEY,
        AWS_SECRET_ACCESS_KEY=SECRET_KEY,
        SEAGRASS_SECRET_KEY="multi-host-test",
        SEAGRASS_EMBEDDED_WORKER="never",
        SEAGRASS_WORKER_TORCH_THREADS="1",
        OMP_NUM_THREADS="1",
        SEAGRASS_JOB_HEARTBEAT_S="0.5",
        SEAGRASS_JOB_STALE_AFTER_S="4",
        SEAGRASS_REAPER_INTERVAL_S="1",
        PYTHONUNBUFFERED="1",
    )
    return env


@pytest.fixture
def cluster(tmp_path: Path) -> Iterator[Cluster]:
    _require_namespaces()
    for stale in Path(tempfile.gettempdir()).glob(f"{netns.PREFIX}pg-*"):  # a crashed run's
        shutil.rmtree(stale, ignore_errors=True)
    pg_root = Path(tempfile.mkdtemp(prefix=f"{netns.PREFIX}pg-"))  # postgres must reach it
    shutil.chown(pg_root, "postgres", "postgres")
    with netns.network(["a", "b", "c", "d"]) as hosts:
        folders = {}
        for name in hosts:
            folders[name] = tmp_path / f"host-{name}"
            (folders[name] / "tmp").mkdir(parents=True)
        a = netns.InHost(hosts["a"])
        endpoint = f"http://{hosts['d'].address}:{S3_PORT}"
        cluster = Cluster(hosts, folders, _app_env(hosts["d"].address, endpoint), a)
        try:
            _start_host_d(cluster, pg_root)
            yield cluster
        finally:
            cluster.stop_all()
            a.close()
            shutil.rmtree(pg_root, ignore_errors=True)
    assert not [n for n in netns.existing() if n.startswith(netns.PREFIX)]


def _make_token(cluster: Cluster) -> str:
    script = (
        "from app.auth import service\n"
        "from app.config import get_settings\n"
        "from app.db import create_db_engine, make_sessionmaker\n"
        "factory = make_sessionmaker(create_db_engine(get_settings().database_url))\n"
        "with factory() as session:\n"
        "    user = service.create_user(\n"
        "        session, 'lab@example.org', 'pw-pw-pw-pw', may_create_projects=True\n"
        "    )\n"
        "    _, token = service.create_api_token(session, user, 'multi-host')\n"
        "    session.commit()\n"
        "print(token)\n"
    )
    return cluster.run("a", [sys.executable, "-c", script]).strip().splitlines()[-1]


def _seagrass(*args: str) -> list[str]:
    return [str(BIN / "seagrass"), *args]


def _worker(queues: str, name: str) -> list[str]:
    return _seagrass(
        "worker", "--queues", queues, "--pool", "prefork", "--concurrency", "1",
        "--hostname", f"{name}@%h",
    )  # fmt: skip


def test_upload_train_predict_export_across_hosts(cluster: Cluster, tmp_path: Path) -> None:
    started = time.monotonic()
    hosts, a = cluster.hosts, cluster.a
    for host in hosts.values():  # no way out: the hosts' only route is their own subnet
        routes = subprocess.run(
            ["ip", "-n", host.netns, "route"], check=True, capture_output=True, text=True
        ).stdout.split("\n")
        assert [r.split()[0] for r in routes if r.strip()] == [f"{netns.SUBNET}.0/24"], routes

    cluster.run("a", _seagrass("db", "upgrade"))
    token = _make_token(cluster)
    api_url = f"http://{hosts['a'].address}:{API_PORT}"
    cluster.start("api", "a", _seagrass("serve", "--host", hosts["a"].address,
                                        "--port", str(API_PORT), "--no-migrate"))  # fmt: skip
    cluster.start("worker-b", "b", _worker("train", "train"))
    cluster.start("worker-c", "c", _worker("inference,cpu", "cpu"))
    cluster.wait_port(hosts["a"].address, API_PORT, "api")

    owner = {"Authorization": f"Bearer {token}"}
    http = a(lambda: httpx.Client(base_url=api_url, headers=owner, timeout=30))

    def call(method: str, url: str, **kwargs: Any) -> httpx.Response:
        return a(lambda: http.request(method, url, **kwargs))

    def wait_job(base: str, job_id: int, done: Callable[[dict[str, Any]], bool], timeout_s: float,
                 logs: tuple[str, ...] = ("worker-b", "worker-c")) -> dict[str, Any]:  # fmt: skip
        deadline = time.monotonic() + timeout_s
        while True:
            job = call("GET", f"{base}/jobs/{job_id}").json()
            if done(job):
                return job
            if time.monotonic() > deadline:
                tails = "\n".join(f"--- {n}\n{cluster.tail(n)}" for n in logs)
                raise AssertionError(f"job {job_id} stuck: {job}\n{tails}")
            time.sleep(0.25)

    def finished(job: dict[str, Any]) -> bool:
        return job["state"] in FINISHED

    # 1. Upload a tagged survey through A.
    project = call(
        "POST", "/api/v1/projects", json={"name": "Reef", "grid_rows": ROWS, "grid_cols": COLS}
    )
    assert project.status_code == 201, project.text
    base = f"/api/v1/projects/{project.json()['id']}"
    survey = make_survey(
        tmp_path / "survey", images=IMAGES, seed=4, rows=ROWS, cols=COLS, cell_size=(32, 32)
    )
    parts = [
        ("files", k.replace("/", "_"), (survey.root / k).read_bytes()) for k in survey.image_keys
    ]
    uploaded = call(
        "POST", f"{base}/images", content=multipart(parts), headers=multipart_headers(owner)
    )
    assert uploaded.status_code == 200, uploaded.text
    outcomes = uploaded.json()["files"]
    assert [o["status"] for o in outcomes] == ["stored"] * IMAGES, outcomes
    ids = {k: o["image_id"] for k, o in zip(survey.image_keys, outcomes, strict=True)}
    shas = {o["image_id"]: o["sha256"] for o in outcomes}
    items = [{"image_id": ids[k], "label": k.split("/")[0]} for k in survey.image_keys]
    assert call("POST", f"{base}/image-labels", json={"items": items}).status_code == 200
    s3 = a(lambda: client_for(cluster.env["SEAGRASS_S3_ENDPOINT_URL"]))

    def bucket_objects() -> dict[str, bytes]:
        def read() -> dict[str, bytes]:
            pages = s3.get_paginator("list_objects_v2").paginate(Bucket=BUCKET, Prefix=PREFIX)
            names = [o["Key"] for page in pages for o in page.get("Contents", [])]
            return {n: s3.get_object(Bucket=BUCKET, Key=n)["Body"].read() for n in names}

        return a(read)

    stored = bucket_objects()
    for image_id, sha in shas.items():
        assert stored[f"{PREFIX}/{sha[:2]}/{sha}"] == (survey.root / next(
            k for k, i in ids.items() if i == image_id)).read_bytes()  # fmt: skip

    # 2. Train on B; the first model becomes active and predicts every image on C.
    train = call("POST", f"{base}/jobs", json={"kind": "train_seafeats", "params": TRAIN})
    assert train.status_code == 202, train.text
    trained = wait_job(base, train.json()["id"], finished, 180)
    assert trained["state"] == "succeeded", f"{trained}\n{cluster.tail('worker-b')}"
    assert cluster.ran_in(trained, "worker-b"), trained["worker"]
    version_id = trained["result"]["model_version_id"]
    # The promotion and its prediction refresh are recorded just after the job succeeds.
    with_predict = wait_job(
        base, train.json()["id"], lambda j: "predict_job_ids" in j["result"], 30
    )
    version = call("GET", f"{base}/models/{version_id}").json()
    assert version["status"] == "active"
    bundle_key = version["file_sha256"]
    bundle = bucket_objects()[f"{PREFIX}/{bundle_key[:2]}/{bundle_key}"]
    assert hashlib.sha256(bundle).hexdigest() == bundle_key
    (predict_id,) = with_predict["result"]["predict_job_ids"]
    predict = wait_job(base, predict_id, finished, 120)
    assert predict["state"] == "succeeded", f"{predict}\n{cluster.tail('worker-c')}"
    assert cluster.ran_in(predict, "worker-c") and predict["result"]["predicted"] == IMAGES
    for image_id in ids.values():
        grids = call("GET", f"{base}/images/{image_id}/predictions").json()
        assert [g["model_version_id"] for g in grids] == [version_id]

    # 3. Export on C into the bucket, downloaded through A; and streamed by A itself.
    export = call("POST", f"{base}/jobs", json={"kind": "export", "params": {"format": "cells"}})
    assert export.status_code == 202, export.text
    exported = wait_job(base, export.json()["id"], finished, 60)
    assert exported["state"] == "succeeded" and cluster.ran_in(exported, "worker-c"), exported
    download = call("GET", f"{base}/jobs/{exported['id']}/file")
    assert download.status_code == 200
    rows = list(csv.DictReader(io.StringIO(download.text)))
    assert len(rows) == IMAGES * ROWS * COLS
    assert {int(r["image_id"]) for r in rows} == set(ids.values())
    assert {r["model_version"] for r in rows} == {f"seafeats-{version_id}"}
    assert all(r["label"] in CLASSES for r in rows)
    assert len({(r["image_id"], r["row"], r["col"]) for r in rows}) == len(rows)
    streamed = call("GET", f"{base}/exports/cells")
    assert streamed.status_code == 200 and streamed.text == download.text
    export_key = exported["result"]["file_key"]
    assert bucket_objects()[f"{PREFIX}/{export_key[:2]}/{export_key}"] == download.content

    # 4. SIGKILL host B's worker mid-training.
    long = call("POST", f"{base}/jobs", json={"kind": "train_seafeats", "params": KILLED_TRAIN})
    assert long.status_code == 202, long.text
    wait_job(
        base,
        long.json()["id"],
        lambda j: (
            j["state"] == "running" and j["progress"] > 0.1 and "epoch" in (j["message"] or "")
        ),
        120,
    )
    cluster.kill("worker-b")
    cluster.start("worker-b2", "b", _worker("train", "train"))
    ended = wait_job(base, long.json()["id"], finished, 150, logs=("worker-b", "worker-b2"))
    if ended["state"] == "failed":
        assert ended["error"] and "heartbeat" in ended["error"], ended
        assert ended["result"] is None or "model_version_id" not in ended["result"]
    else:
        assert ended["state"] == "succeeded" and ended["attempts"] >= 2, ended
    versions = call("GET", f"{base}/models").json()
    assert (ended["state"] == "succeeded") == (len(versions) == 2), versions

    # 5. No partial object anywhere in the bucket: every object is whole under its
    # content key, nothing temporary or half-uploaded is left, and every bundle is a
    # version's. No host kept files of its own beyond its scratch space, now empty.
    objects = bucket_objects()
    temp = [n for n in objects if "/.tmp/" in n]
    uploads = a(lambda: s3.list_multipart_uploads(Bucket=BUCKET).get("Uploads", []))
    assert temp == [] and uploads == [], (temp, uploads)
    for name, data in objects.items():  # nothing here asked for derivatives
        assert hashlib.sha256(data).hexdigest() == name.rsplit("/", 1)[1], f"{name} is not whole"
    bundles = {v["file_sha256"] for v in versions}
    big = {n.rsplit("/", 1)[1] for n, d in objects.items() if len(d) > 1_000_000}
    assert big == bundles, "a bundle in the bucket that no model version owns"
    for name, folder in cluster.folders.items():
        assert not (folder / "data" / "files").exists() or not any(
            p.is_file() for p in (folder / "data" / "files").rglob("*")
        ), f"host {name} stored files locally"
        scratch = folder / "tmp" / "seagrass"
        leftover = [p.name for p in scratch.iterdir()] if scratch.exists() else []
        # A killed job cannot remove its own scratch folder; every finished one did.
        allowed = 1 if name == "b" else 0
        assert len(leftover) <= allowed, f"host {name} kept scratch files: {leftover}"
    print(
        f"multi-host run took {time.monotonic() - started:.1f} s; the killed training "
        f"{ended['state']} after {ended['attempts']} attempt(s)"
    )
