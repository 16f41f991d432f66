"""Shared fixtures: the real sample photo, and the real PostgreSQL and Redis servers.

Tests that need a server are marked ``postgres`` or ``redis``. When the server does not
answer, they are skipped with a loud reason, and under CI=true they fail instead, since
CI machines start both servers before the run.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Iterator
from pathlib import Path
from urllib.parse import urlsplit

import pytest

from tests.support.s3server import S3Server, start_server

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DIR = Path(os.environ.get("SEAGRASS_SHARED_DIR", REPO_ROOT.parent / "shared"))
SAMPLE_PHOTO = SHARED_DIR / "data" / "luderick-example.jpg"

POSTGRES_URL = os.environ.get(
    "SEAGRASS_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test"
)
# Each pytest-xdist process (gw0, gw1, ...) gets a Redis database of its own (15, 14, ...),
# since the worker tests flush theirs.
_XDIST_INDEX = int(os.environ.get("PYTEST_XDIST_WORKER", "gw0").removeprefix("gw") or 0)
REDIS_URL = os.environ.get("SEAGRASS_TEST_REDIS_URL", f"redis://127.0.0.1:6379/{15 - _XDIST_INDEX}")


def _port_open(host: str, port: int) -> bool:
    try:
        with socket.create_connection((host, port), timeout=1.0):
            return True
    except OSError:
        return False


def require_server(name: str, host: str, port: int) -> None:
    """Skip (or, under CI, fail) when a server the test needs is not reachable."""
    if _port_open(host, port):
        return
    message = (
        f"!!! {name} is not reachable at {host}:{port}; run `bash tests/ensure_services.sh` "
        f"or start {name}. Tests that need it are NOT being run. !!!"
    )
    if os.environ.get("CI") == "true":
        pytest.fail(message)
    pytest.skip(message)


@pytest.fixture(scope="session")
def sample_photo() -> Path:
    if not SAMPLE_PHOTO.is_file():
        pytest.fail(f"the shared sample photo is missing: {SAMPLE_PHOTO}")
    return SAMPLE_PHOTO


def _host_port(url: str, default_port: int) -> tuple[str, int]:
    # The server the URL names, not a fixed one: a run on its own port checks that port.
    parts = urlsplit(url)
    return parts.hostname or "127.0.0.1", parts.port or default_port


@pytest.fixture(scope="session")
def postgres_url() -> str:
    require_server("PostgreSQL", *_host_port(POSTGRES_URL, 5432))
    return POSTGRES_URL


@pytest.fixture(scope="session")
def redis_url() -> str:
    require_server("Redis", *_host_port(REDIS_URL, 6379))
    return REDIS_URL


@pytest.fixture(scope="session")
def s3_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[S3Server]:
    """A real S3 HTTP server on loopback for the whole run (moto's server mode)."""
    server = start_server(tmp_path_factory.mktemp("s3") / "server.log")
    try:
        yield server
    finally:
        server.stop()
