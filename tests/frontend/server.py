"""A real service for the browser tests: migrated SQLite, a user, uvicorn and a worker.

Also usable by hand for looking at the UI:
``.venv/bin/python -m tests.frontend.server /tmp/sgdev 8765`` (Ctrl-C stops it).
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

from tests.support.tiny_clip import TinyClip, build_tiny_clip

REPO_ROOT = Path(__file__).resolve().parents[2]
EMAIL = "ecologist@example.org"
PASSWORD = "seagrass-meadow-2024"


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


def service_env(root: Path, port: int) -> dict[str, str]:
    env = dict(os.environ)
    env.update(
        {
            "SEAGRASS_DATABASE_URL": f"sqlite:///{root / 'seagrass.db'}",
            "SEAGRASS_DATA_DIR": str(root),
            "SEAGRASS_STORAGE_DIR": str(root / "files"),
            "SEAGRASS_BROKER_URL": "",
            "SEAGRASS_BROKER_DIR": str(root / "broker"),
            "SEAGRASS_SECRET_KEY": "browser-tests-secret",
            "SEAGRASS_HOST": "127.0.0.1",
            "SEAGRASS_PORT": str(port),
            "SEAGRASS_LOG_LEVEL": "WARNING",
            "SEAGRASS_WORKER_TORCH_THREADS": "1",
            "SEAGRASS_API_TORCH_THREADS": "1",
            "SEAGRASS_JOB_HEARTBEAT_S": "1",
            "SEAGRASS_BROKER_POLL_INTERVAL_S": "0.05",
            "OMP_NUM_THREADS": "1",
            "PYTHONUNBUFFERED": "1",
        }
    )
    env.pop("SEAGRASS_EMBEDDED_WORKER", None)
    return env


_SETUP = """
from sqlalchemy import text
from app import migrate
from app.auth import service
from app.db import create_db_engine, make_sessionmaker
from app.config import get_settings
url = get_settings().database_url
migrate.upgrade(url)
engine = create_db_engine(url)
with make_sessionmaker(engine)() as session:
    service.create_user(session, {email!r}, {password!r}, is_admin=True)
    session.commit()
with engine.connect() as connection:
    # Fold the WAL into the main file so a plain copy of it is a whole database.
    connection.execute(text("PRAGMA wal_checkpoint(TRUNCATE)"))
engine.dispose()
"""


def seed_database(root: Path) -> Path:
    """A migrated SQLite file holding the tests' admin user, under ``root``."""
    root.mkdir(parents=True, exist_ok=True)
    subprocess.run(
        [sys.executable, "-c", _SETUP.format(email=EMAIL, password=PASSWORD)],
        env=service_env(root, free_port()),
        cwd=REPO_ROOT,
        check=True,
    )
    return root / "seagrass.db"


@dataclass
class Service:
    root: Path
    port: int
    env: dict[str, str]
    # A database from seed_database to copy; without one, start() makes its own.
    seed: Path | None = None
    api: subprocess.Popen[bytes] | None = None
    worker: subprocess.Popen[bytes] | None = None
    logs: list[Path] = field(default_factory=list)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self, *, worker: bool = True) -> Service:
        self.root.mkdir(parents=True, exist_ok=True)
        if self.seed is not None:
            shutil.copyfile(self.seed, self.root / "seagrass.db")
        else:
            seed_database(self.root)
        api_log = self.root / "api.log"
        self.logs.append(api_log)
        self.api = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "uvicorn",
                "app.main:create_app",
                "--factory",
                "--host",
                "127.0.0.1",
                "--port",
                str(self.port),
                "--log-level",
                "warning",
            ],
            env=self.env,
            cwd=REPO_ROOT,
            stdout=api_log.open("wb"),
            stderr=subprocess.STDOUT,
        )
        if worker:
            self.start_worker()
        self.wait_ready()
        return self

    def start_worker(self) -> None:
        from app.queue import QUEUES
        from app.worker_cli import worker_command

        worker_log = self.root / "worker.log"
        self.logs.append(worker_log)
        argv = worker_command(QUEUES, concurrency=1, pool="solo", loglevel="WARNING")
        self.worker = subprocess.Popen(
            argv,
            env=self.env,
            cwd=REPO_ROOT,
            stdout=worker_log.open("wb"),
            stderr=subprocess.STDOUT,
        )

    def wait_ready(self, timeout_s: float = 180.0) -> None:
        # Generous: on a shared, loaded machine importing torch alone can take a minute.
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.api is not None and self.api.poll() is not None:
                raise RuntimeError(f"the API exited early:\n{self.log_tail()}")
            try:
                with urllib.request.urlopen(f"{self.url}/healthz", timeout=1) as res:
                    if res.status == 200:
                        return
            except OSError:
                time.sleep(0.2)
        raise RuntimeError(f"the API did not answer within {timeout_s} s:\n{self.log_tail()}")

    def log_tail(self, chars: int = 4000) -> str:
        out = []
        for path in self.logs:
            if path.exists():
                out.append(f"--- {path.name}\n{path.read_text(errors='replace')[-chars:]}")
        return "\n".join(out)

    def stop(self, grace_s: float = 15.0) -> None:
        """SIGTERM to the worker and the API at once; whatever is still running after
        ``grace_s`` is killed."""
        running = [p for p in (self.worker, self.api) if p is not None and p.poll() is None]
        for proc in running:
            proc.terminate()
        deadline = time.monotonic() + grace_s
        for proc in running:
            try:
                proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def make_service(
    root: Path,
    port: int | None = None,
    *,
    tiny_clip: bool = True,
    clip: TinyClip | None = None,
    seed: Path | None = None,
) -> Service:
    """A service under ``root``; ``clip`` and ``seed`` reuse parts built once for many."""
    port = port or free_port()
    env = service_env(root, port)
    if tiny_clip:
        tiny = clip or build_tiny_clip(root / "clip")
        env["SEAGRASS_CLIP_MODEL"] = str(tiny.config)
        env["SEAGRASS_CLIP_PRETRAINED"] = str(tiny.checkpoint)
    return Service(root=root, port=port, env=env, seed=seed)


if __name__ == "__main__":  # pragma: no cover - manual use
    root = Path(sys.argv[1] if len(sys.argv) > 1 else "/tmp/sgdev")
    service = make_service(root, int(sys.argv[2]) if len(sys.argv) > 2 else None)
    import signal

    def _stop(*_: object) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _stop)
    service.start(worker="--no-worker" not in sys.argv)
    print(f"{service.url}/  sign in as {EMAIL} / {PASSWORD}", flush=True)
    try:
        while True:
            time.sleep(1)
    except KeyboardInterrupt:
        pass
    finally:
        service.stop()
