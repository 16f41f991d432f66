"""Restarts mid-work, on the production process set (tests/support/production.py):
a PostgreSQL cluster and a Redis server of the test's own, ``seagrass serve`` with two
API processes behind one port, and a separate ``seagrass worker``.

Redis is killed (SIGKILL) and started again, PostgreSQL is crashed (``pg_ctl stop -m
immediate``) and started again, and an API process is killed in the middle of a
streaming upload and of a cell save. Each time: nothing stored is lost or
half-written, the service answers 503 with Retry-After (never a hang, never a 500)
while a server it needs is away, and work goes on once it is back.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import signal
import socket
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import httpx
import pytest
import redis as redis_client
from sqlalchemy import func, select

from app.db import create_db_engine, make_sessionmaker
from app.images.models import Image
from app.jobs.models import Job
from app.labels.models import ImageLabel, PatchLabel
from app.storage import LocalStorage
from app.storage.derivatives import derivative_key
from tests.app.helpers import BOUNDARY, jpeg_bytes, multipart
from tests.support.factories import add_model_version
from tests.support.production import (
    PostgresCluster,
    Production,
    RedisServer,
    Seeded,
    production_set,
    require_servers,
    wait_until,
)

pytestmark = [pytest.mark.slow, pytest.mark.postgres, pytest.mark.redis, pytest.mark.timeout(900)]

# What a request may take while a server it needs is away: the broker's connect
# timeout (2 s) or a refused database connection, plus a loaded machine's slack.
ANSWER_WITHIN_S = 10.0
ROWS, COLS = 2, 3


@dataclass
class Stack:
    production: Production
    seeded: Seeded
    cluster: PostgresCluster
    redis: RedisServer

    def client(self) -> httpx.Client:
        return httpx.Client(
            base_url=f"{self.production.base}/api/v1",
            headers={"Authorization": f"Bearer {self.seeded.token}"},
            timeout=60.0,
        )

    def ready(self, api_processes: int = 1) -> None:
        """Every server up and at least ``api_processes`` API processes serving (a test
        before may have left one to be restarted by uvicorn's supervisor)."""
        if not self.redis.ping():
            self.redis.start()
        wait_until(
            f"{api_processes} API processes",
            lambda: len(self.production.serving_pids()) >= api_processes and self.serving(),
            400,
            self.production.logs,
        )

    def serving(self) -> bool:
        with self.client() as http, contextlib.suppress(httpx.HTTPError):
            return http.get(f"/projects/{self.seeded.project_id}").status_code == 200
        return False

    def session(self) -> Any:
        engine = create_db_engine(self.production.database_url)
        return contextlib.closing(make_sessionmaker(engine)())

    def storage(self) -> LocalStorage:
        return LocalStorage(self.production.root / "data" / "files")


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    require_servers("the restart tests are")
    root = tmp_path_factory.mktemp("restarts")
    cluster = PostgresCluster()
    redis = RedisServer(root / "redis")
    try:
        cluster.start()
        redis.start()
        # No train consumer: a training job stays queued in Redis (see the Redis test).
        with production_set(
            root / "set", cluster, redis, database="restarts", worker_queues="cpu,inference"
        ) as (production, seeded):
            yield Stack(production, seeded, cluster, redis)
    finally:
        redis.kill()
        cluster.remove()


# ------------------------------------------------------------------ helpers


def _photos(count: int, salt: int) -> list[bytes]:
    return [jpeg_bytes(64, 48, ((salt * 37 + n * 11) % 256, n * 9 % 256, 60)) for n in range(count)]


def _upload_body(photos: list[bytes], prefix: str) -> bytes:
    return multipart([("files", f"{prefix}-{n:02d}.jpg", data) for n, data in enumerate(photos)])


def _open_request(
    port: int, method: str, path: str, token: str, content_type: str, body: bytes, sent: int
) -> socket.socket:
    """A raw HTTP/1.1 request whose first ``sent`` body bytes are on the wire."""
    sock = socket.create_connection(("127.0.0.1", port), timeout=30)
    head = (
        f"{method} {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n"
        f"Authorization: Bearer {token}\r\nContent-Type: {content_type}\r\n"
        f"Content-Length: {len(body)}\r\n\r\n"
    )
    sock.sendall(head.encode() + body[:sent])
    return sock


def _reply(sock: socket.socket) -> bytes:
    """Whatever the server sent before the connection ended (b'' when it sent nothing)."""
    data = b""
    with contextlib.suppress(ConnectionResetError, TimeoutError):
        while chunk := sock.recv(65536):
            data += chunk
    sock.close()
    return data


def _answered_by(production: Production) -> int:
    """The API process that answers a health check on a new connection (it must answer)."""
    sock = socket.create_connection(("127.0.0.1", production.port), timeout=30)
    sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: keep-alive\r\n\r\n")
    pid = production.pid_serving(sock)
    reply = sock.recv(65536)
    sock.close()
    assert reply.startswith(b"HTTP/1.1 200"), reply[:200]
    return pid


def _assert_whole(stack: Stack, project_id: int) -> dict[str, int]:
    """Every photo row names a whole file, and every stored object is whole: a content
    key is its own SHA-256, a derivative belongs to a stored photo. Returns sha -> id."""
    store = stack.storage()
    with stack.session() as session:
        rows = dict(
            session.execute(
                select(Image.sha256, Image.id).where(Image.project_id == project_id)
            ).all()
        )
        every_sha = set(session.scalars(select(Image.sha256)))
    for sha in rows:
        assert store.exists(sha), f"photo row {rows[sha]} names a missing file"
    derivatives = {derivative_key(sha, kind) for sha in every_sha for kind in ("thumb", "display")}
    for key in store.iter_keys():
        if key in derivatives:
            continue
        digest = hashlib.sha256(store.path_for(key).read_bytes()).hexdigest()
        assert digest == key, f"stored object {key} is not whole (its hash is {digest})"
    return {sha: int(image_id) for sha, image_id in rows.items()}


def _new_project(http: httpx.Client, name: str) -> int:
    made = http.post("/projects", json={"name": name, "grid_rows": ROWS, "grid_cols": COLS})
    assert made.status_code == 201, made.text
    return int(made.json()["id"])


def _upload(http: httpx.Client, project_id: int, photos: list[bytes], prefix: str) -> list[Any]:
    sent = http.post(
        f"/projects/{project_id}/images",
        content=_upload_body(photos, prefix),
        headers={"Content-Type": f"multipart/form-data; boundary={BOUNDARY}"},
    )
    assert sent.status_code == 200, sent.text
    return list(sent.json()["files"])


def _assert_retry_later(response: httpx.Response, elapsed: float, what: str) -> dict[str, Any]:
    assert response.status_code == 503, f"{what}: {response.status_code} {response.text}"
    assert int(response.headers["Retry-After"]) > 0, what
    assert response.headers["Content-Type"].startswith("application/problem+json"), what
    assert elapsed < ANSWER_WITHIN_S, f"{what} took {elapsed:.1f}s"
    print(f"{what}: 503 in {elapsed:.2f}s")
    body: dict[str, Any] = response.json()
    return body


def _timed(send: Any) -> tuple[httpx.Response, float]:
    started = time.monotonic()
    response = send()
    return response, time.monotonic() - started


def _wait_job(http: httpx.Client, project_id: int, job_id: int, timeout_s: float = 180) -> Any:
    box: dict[str, Any] = {}

    def done() -> bool:
        box.update(http.get(f"/projects/{project_id}/jobs/{job_id}").json())
        return box["state"] in ("succeeded", "failed", "cancelled")

    wait_until(f"job {job_id}", done, timeout_s)
    return box


# ------------------------------------------------------------------ API process killed


def test_api_process_killed_mid_upload_keeps_whole_photos_or_none(stack: Stack) -> None:
    stack.ready(api_processes=2)
    production = stack.production
    with stack.client() as http:
        project_id = _new_project(http, "Upload killed")
    photos = _photos(13, salt=1)
    body = _upload_body(photos, "killed")
    # Twelve photos whole and the thirteenth half sent: past eight files in flight the
    # server records rows while the body still streams.
    cut = body.index(photos[12]) + len(photos[12]) // 2
    path = f"/api/v1/projects/{project_id}/images"
    sock = _open_request(
        production.port,
        "POST",
        path,
        stack.seeded.token,
        f"multipart/form-data; boundary={BOUNDARY}",
        body,
        cut,
    )
    victim = production.pid_serving(sock)

    def some_rows() -> bool:
        with stack.session() as session:
            count = session.scalar(select(func.count()).where(Image.project_id == project_id))
            return bool(count)

    wait_until("the first rows of the streaming upload", some_rows, 120, production.logs)
    os.kill(victim, signal.SIGKILL)
    reply = _reply(sock)
    # No answer at all: the client sees a dropped connection, which it retries.
    assert b"HTTP/1.1 2" not in reply, reply[:300]

    kept = _assert_whole(stack, project_id)
    shas = [hashlib.sha256(p).hexdigest() for p in photos]
    assert 1 <= len(kept) <= 12 and set(kept) <= set(shas[:12]), len(kept)
    assert not stack.storage().exists(shas[12]), "the half-sent photo reached the store"

    # The other process answers meanwhile; the client's retry completes the upload.
    assert _answered_by(production) != victim
    with stack.client() as http:
        outcomes = _upload(http, project_id, photos, "killed")
    assert {o["status"] for o in outcomes} <= {"stored", "duplicate"}, outcomes
    assert [o["status"] for o in outcomes].count("duplicate") == len(kept), outcomes
    after = _assert_whole(stack, project_id)
    assert set(after) == set(shas) and len(after) == 13


def _cells(http: httpx.Client, image_id: int) -> tuple[int, dict[tuple[int, int], int]]:
    state = http.get(f"/images/{image_id}/cells")
    assert state.status_code == 200, state.text
    body = state.json()
    return body["version"], {(c["row"], c["col"]): c["label"] for c in body["cells"]}


def _cells_body(base: int, labels: dict[tuple[int, int], int]) -> bytes:
    cells = [{"row": r, "col": c, "label": label} for (r, c), label in labels.items()]
    return json.dumps({"base_version": base, "cells": cells}).encode()


def test_api_process_killed_mid_cell_save_keeps_saved_cells(stack: Stack) -> None:
    stack.ready(api_processes=2)
    production = stack.production
    with stack.client() as http:
        project_id = _new_project(http, "Cells killed")
        [stored] = _upload(http, project_id, _photos(1, salt=2), "cells")
        image_id = stored["image_id"]
        first = {(r, c): (r + c) % 2 for r in range(ROWS) for c in range(COLS)}
        saved = http.put(
            f"/images/{image_id}/cells",
            content=_cells_body(0, first),
            headers={"Content-Type": "application/json"},
        )
        assert saved.status_code == 200, saved.text
        version = saved.json()["version"]
    second = {cell: 2 for cell in first}
    body = _cells_body(version, second)
    path = f"/api/v1/images/{image_id}/cells"

    # 1. Killed while the save's body is half sent: nothing of it is kept.
    sock = _open_request(
        production.port, "PUT", path, stack.seeded.token, "application/json", body, len(body) // 2
    )
    victim = production.pid_serving(sock)
    os.kill(victim, signal.SIGKILL)
    assert b"HTTP/1.1 2" not in _reply(sock)
    assert _answered_by(production) != victim  # the other process answers
    with stack.client() as http:
        assert _cells(http, image_id) == (version, first)

    # 2. Killed as soon as the whole save is sent: it happened in full or not at all.
    stack.ready(api_processes=2)
    sock = _open_request(
        production.port, "PUT", path, stack.seeded.token, "application/json", body, len(body)
    )
    with contextlib.suppress(ProcessLookupError):
        os.kill(production.pid_serving(sock), signal.SIGKILL)
    answered = _reply(sock)
    with stack.client() as http:
        now_version, now_cells = _cells(http, image_id)
        assert (now_version, now_cells) in ((version, first), (version + 1, second)), now_cells
        # The client retries its save: done now, or refused as stale with the state
        # that shows it was done.
        retried = http.put(
            f"/images/{image_id}/cells", content=body, headers={"Content-Type": "application/json"}
        )
        assert retried.status_code in (200, 409), retried.text
        assert _cells(http, image_id) == (version + 1, second)
    if b"HTTP/1.1 200" in answered:
        assert now_version == version + 1


# ------------------------------------------------------------------ Redis killed


def test_redis_killed_jobs_answer_503_uploads_store_and_work_resumes(stack: Stack) -> None:
    stack.ready()
    redis = stack.redis
    with stack.client() as http:
        project_id = _new_project(http, "Redis killed")
        # An active model: each upload queues predictions of its photos.
        with stack.session() as session:
            add_model_version(
                session, stack.storage(), stack.production.root, project_id, status="active"
            )
        _upload(http, project_id, _photos(2, salt=3), "before")
        jobs = f"/projects/{project_id}/jobs"
        # A training job: no worker here takes the train queue, so it waits in Redis.
        waiting = http.post(jobs, json={"kind": "pretrain_simclr"})
        assert waiting.status_code == 202, waiting.text

        redis.kill()
        refused, elapsed = _timed(
            lambda: http.post(jobs, json={"kind": "export", "params": {"format": "cells"}})
        )
        problem = _assert_retry_later(refused, elapsed, "a job while Redis is down")
        assert "not queued" in problem["detail"] or "not reachable" in problem["detail"]
        failed = [j for j in http.get(jobs).json()["items"] if j["kind"] == "export"]
        assert [j["state"] for j in failed] == ["failed"] and "not queued" in failed[0]["error"]
        # Uploads, tags and reads need no broker: the upload stores its photos, and only
        # the predictions it would queue are recorded as not queued.
        outcomes, elapsed = _timed(lambda: _upload(http, project_id, _photos(2, salt=4), "down"))
        assert [o["status"] for o in outcomes] == ["stored", "stored"] and elapsed < 30
        print(f"an upload while Redis is down: stored in {elapsed:.2f}s")
        predicts = [j for j in http.get(jobs).json()["items"] if j["kind"] == "predict"]
        assert any(j["state"] == "failed" and "not queued" in j["error"] for j in predicts)
        tagged = http.put(f"/images/{outcomes[0]['image_id']}/label", json={"label": 1})
        assert tagged.status_code == 200, tagged.text

        redis.start()  # same port and folder: the AOF brings the queued message back
        broker = redis_client.Redis.from_url(redis.url(0))
        assert broker.llen("train") == 1, "the queued training message was lost"
        broker.close()
        # The worker reconnects; a new job and the retried one run to the end.
        again = http.post(jobs, json={"kind": "export", "params": {"format": "cells"}})
        assert again.status_code == 202, again.text
        assert _wait_job(http, project_id, again.json()["id"])["state"] == "succeeded"
        retried = http.post(f"{jobs}/{failed[0]['id']}/retry")
        assert retried.status_code == 202, retried.text
        assert _wait_job(http, project_id, retried.json()["id"])["state"] == "succeeded"
        cancelled = http.post(f"{jobs}/{waiting.json()['id']}/cancel")
        assert cancelled.status_code == 200, cancelled.text
    assert len(_assert_whole(stack, project_id)) == 4


# ------------------------------------------------------------------ PostgreSQL crashed


def test_postgres_crash_answers_503_and_recovers_with_nothing_lost(stack: Stack) -> None:
    stack.ready()
    with stack.client() as http:
        project_id = _new_project(http, "Postgres crashed")
        stored = _upload(http, project_id, _photos(3, salt=5), "pg")
        ids = [o["image_id"] for o in stored]
        assert http.put(f"/images/{ids[0]}/label", json={"label": 2}).status_code == 200
        cells = {(r, c): 1 for r in range(ROWS) for c in range(COLS)}
        saved = http.put(
            f"/images/{ids[1]}/cells",
            content=_cells_body(0, cells),
            headers={"Content-Type": "application/json"},
        )
        assert saved.status_code == 200, saved.text

        stack.cluster.stop("immediate")  # a crash: committed work must survive in the WAL
        try:
            listed, elapsed = _timed(lambda: http.get(f"/projects/{project_id}/images"))
            body = _assert_retry_later(listed, elapsed, "a listing while the database is down")
            assert "database" in body["detail"] and "retry" in body["detail"]
            save, elapsed = _timed(
                lambda: http.put(
                    f"/images/{ids[2]}/cells",
                    content=_cells_body(0, cells),
                    headers={"Content-Type": "application/json"},
                )
            )
            _assert_retry_later(save, elapsed, "a cell save while the database is down")
            upload, elapsed = _timed(
                lambda: http.post(
                    f"/projects/{project_id}/images",
                    content=_upload_body(_photos(1, salt=6), "down"),
                    headers={"Content-Type": f"multipart/form-data; boundary={BOUNDARY}"},
                )
            )
            _assert_retry_later(upload, elapsed, "an upload while the database is down")
        finally:
            stack.cluster.start()

        # Pooled connections the crash closed are replaced (pre-ping): no request fails.
        listing = http.get(f"/projects/{project_id}/images")
        assert listing.status_code == 200, listing.text
        assert sorted(i["id"] for i in listing.json()["items"]) == sorted(ids)
        assert http.get(f"/images/{ids[0]}/label").json()["label"] == 2
        assert _cells(http, ids[1]) == (saved.json()["version"], cells)
        again = http.put(
            f"/images/{ids[2]}/cells",
            content=_cells_body(0, cells),
            headers={"Content-Type": "application/json"},
        )
        assert again.status_code == 200, again.text
    with stack.session() as session:
        assert session.scalar(select(func.count()).where(ImageLabel.image_id == ids[0])) == 1
        assert session.scalar(select(func.count()).where(PatchLabel.image_id == ids[1])) == 6
        assert session.scalar(select(func.count()).select_from(Job)) is not None
    _assert_whole(stack, project_id)
