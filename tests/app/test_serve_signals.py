"""``seagrass serve`` leaves no process behind, however it is stopped.

A real ``serve`` with its embedded worker: the worker reports its queues through a
heartbeat, and after SIGTERM, SIGINT or even SIGKILL of ``serve`` no process of that
installation is left running (an orphaned worker would consume the next start's queue).
"""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

from tests.frontend.server import free_port, service_env

REPO_ROOT = Path(__file__).resolve().parents[2]
MARKER = "SEAGRASS_TEST_SERVE_MARKER"
SERVE = "from app.cli import main; raise SystemExit(main())"


def _processes_with(marker: str) -> list[int]:
    """Pids whose environment carries ``marker`` (children inherit it)."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            environ = (entry / "environ").read_bytes()
            state = (entry / "stat").read_text().split(") ", 1)[1][0]
        except OSError:
            continue
        if state != "Z" and f"{MARKER}={marker}".encode() in environ.split(b"\0"):
            found.append(int(entry.name))
    return found


def _wait_for(predicate: object, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():  # type: ignore[operator]
            return
        time.sleep(0.2)
    raise AssertionError(f"timed out waiting for {what}")


def _live_worker_queues(db: Path) -> set[str]:
    try:
        with sqlite3.connect(db) as connection:
            rows = connection.execute("SELECT queues FROM worker_heartbeats").fetchall()
    except sqlite3.Error:
        return set()
    return {queue.strip('[]" ') for (queues,) in rows for queue in queues.split(",")}


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs /proc to find processes")
@pytest.mark.parametrize("how", [signal.SIGTERM, signal.SIGINT, signal.SIGKILL])
def test_no_process_outlives_serve(tmp_path: Path, how: signal.Signals) -> None:
    marker = uuid.uuid4().hex
    port = free_port()
    env = service_env(tmp_path, port)
    del env["SEAGRASS_BROKER_DIR"]  # under SEAGRASS_DATA_DIR by default
    env.update({MARKER: marker, "SEAGRASS_WORKER_HEARTBEAT_S": "0.5"})
    log = (tmp_path / "serve.log").open("wb")
    serve = subprocess.Popen(
        [sys.executable, "-c", SERVE, "serve", "--port", str(port)],
        cwd=REPO_ROOT,
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    try:
        _wait_for(
            lambda: _live_worker_queues(tmp_path / "seagrass.db") >= {"cpu", "train", "inference"},
            90,
            "the embedded worker's heartbeat",
        )
        assert (tmp_path / "broker" / "messages").is_dir()
        assert len(_processes_with(marker)) >= 2  # serve, the worker and its pool
        serve.send_signal(how)
        serve.wait(timeout=60)
        _wait_for(lambda: not _processes_with(marker), 60, "every process of serve to exit")
        if how != signal.SIGKILL:
            assert b"Traceback" not in (tmp_path / "serve.log").read_bytes()
        if how != signal.SIGKILL:
            # A clean stop also takes the worker's heartbeat away.
            assert _live_worker_queues(tmp_path / "seagrass.db") == set()
    finally:
        if serve.poll() is None:
            serve.kill()
            serve.wait()
        for pid in _processes_with(marker):
            os.kill(pid, signal.SIGKILL)
        log.close()
