"""A user's cap on open event streams holds for the installation, not per API process:
on the production process set (tests/support/production.py), streams opened through
both of ``seagrass serve``'s two API processes count against one cap in Redis."""

from __future__ import annotations

import contextlib
import socket
import time
from collections.abc import Iterator

import pytest

from tests.support.production import (
    PostgresCluster,
    Production,
    RedisServer,
    Seeded,
    dump_on_failure,
    production_set,
    require_servers,
)

pytestmark = [pytest.mark.slow, pytest.mark.postgres, pytest.mark.redis, pytest.mark.timeout(600)]

STREAMS = 3


@pytest.fixture(scope="module")
def running(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Production, Seeded]]:
    require_servers("the shared-cap test is")
    root = tmp_path_factory.mktemp("caps")
    cluster = PostgresCluster()
    redis = RedisServer(root / "redis")
    try:
        cluster.start()
        redis.start()
        with production_set(
            root / "set",
            cluster,
            redis,
            database="caps",
            worker_queues=None,
            SEAGRASS_EVENT_STREAMS_PER_USER=str(STREAMS),
        ) as started:
            yield started
    finally:
        redis.kill()
        cluster.remove()


def _connections_per_process(production: Production, each: int) -> dict[int, list[socket.socket]]:
    """New connections sorted by the API process that accepted them, until both
    processes have ``each`` (the kernel chooses which process accepts one)."""
    by_pid: dict[int, list[socket.socket]] = {}
    for _ in range(60):
        sock = socket.create_connection(("127.0.0.1", production.port), timeout=30)
        by_pid.setdefault(production.pid_serving(sock), []).append(sock)
        if len(by_pid) == 2 and all(len(socks) >= each for socks in by_pid.values()):
            return by_pid
    raise AssertionError(f"connections did not reach both API processes: {by_pid.keys()}")


def _open_stream(sock: socket.socket, seeded: Seeded, timeout_s: int = 120) -> bytes:
    """Ask for the project's job events on ``sock``; the answer's head (and, for a
    refusal, its body)."""
    path = f"/api/v1/projects/{seeded.project_id}/jobs/events?timeout={timeout_s}"
    head = f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nAuthorization: Bearer {seeded.token}"
    sock.sendall(f"{head}\r\n\r\n".encode())
    data = b""
    while b"\r\n\r\n" not in data or (data.startswith(b"HTTP/1.1 4") and b"}" not in data):
        chunk = sock.recv(65536)
        if not chunk:
            break
        data += chunk
    return data


def test_event_streams_are_capped_across_api_processes(
    running: tuple[Production, Seeded],
) -> None:
    production, seeded = running
    by_pid = _connections_per_process(production, each=STREAMS)
    one, two = (by_pid[pid] for pid in sorted(by_pid))
    try:
        # Two streams through one process and one through the other fill the cap.
        short = _open_stream(one[0], seeded, timeout_s=8)
        assert short.startswith(b"HTTP/1.1 200"), dump_on_failure(production)
        assert _open_stream(one[1], seeded).startswith(b"HTTP/1.1 200")
        assert _open_stream(two[0], seeded).startswith(b"HTTP/1.1 200")
        # Each process alone would allow three; together they refuse a fourth.
        for sock in (one[2], two[1]):
            refused = _open_stream(sock, seeded)
            assert refused.startswith(b"HTTP/1.1 429"), refused[:300]
            assert f"at most {STREAMS} open event streams per user".encode() in refused
            assert b"retry-after" in refused.lower()
        # The short stream ends on its own; its slot is free for the other process.
        one[0].settimeout(60)
        started = time.monotonic()
        tail = b""
        with contextlib.suppress(ConnectionResetError):
            while not tail.endswith(b"0\r\n\r\n") and (chunk := one[0].recv(65536)):
                tail = (tail + chunk)[-16:]
        assert time.monotonic() - started < 30
        accepted = _open_stream(two[2], seeded)
        assert accepted.startswith(b"HTTP/1.1 200"), accepted[:300]
    finally:
        for sock in [*one, *two]:
            sock.close()
