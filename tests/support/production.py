"""The production process set, owned by the test that starts it: a throwaway PostgreSQL
cluster (``initdb``/``pg_ctl``), a ``redis-server`` configured as docker-compose.yml
configures it (AOF on, no snapshots), ``seagrass serve`` with two API processes behind
one port (no embedded worker), and a separate ``seagrass worker``.

Each server can be killed and started again on the same port and data, which the
shared servers at 5432/6379 must never be. ``bench/soak.py --production`` uses the same
set.
"""

from __future__ import annotations

import contextlib
import glob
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

REPO_ROOT = Path(__file__).resolve().parents[2]
SEAGRASS_BIN = Path(sys.executable).with_name("seagrass")


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def wait_until(
    what: str, check: Callable[[], bool], timeout_s: float, log: Callable[[], str] = str
) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if check():
            return
        time.sleep(0.1)
    raise AssertionError(f"{what} not within {timeout_s}s\n{log()[-3000:]}")


def _port_open(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.5):
            return True
    except OSError:
        return False


# ------------------------------------------------------------------ PostgreSQL


def postgres_bin_dir() -> Path | None:
    """The folder of initdb and pg_ctl: Debian's versioned one, newest first, or PATH."""
    for folder in sorted(glob.glob("/usr/lib/postgresql/*/bin"), reverse=True):
        if (Path(folder) / "initdb").is_file() and (Path(folder) / "pg_ctl").is_file():
            return Path(folder)
    found = shutil.which("pg_ctl")
    if found and shutil.which("initdb"):
        return Path(found).resolve().parent
    return None


def missing_servers() -> str | None:
    """Why the production set cannot run here, or None."""
    if postgres_bin_dir() is None:
        return "initdb/pg_ctl (PostgreSQL server binaries) are not installed"
    if shutil.which("redis-server") is None:
        return "redis-server is not installed"
    if os.geteuid() == 0:
        try:
            import pwd

            pwd.getpwnam("postgres")
        except KeyError:
            return "running as root without a 'postgres' user to run PostgreSQL as"
    return None


def require_servers(what: str) -> None:
    """Skip ``what`` loudly where the production set cannot run; on CI, fail instead."""
    reason = missing_servers()
    if reason:
        message = f"!!! {reason}: {what} NOT being run. !!!"
        if os.environ.get("CI") == "true":
            pytest.fail(message)
        pytest.skip(message)


class PostgresCluster:
    """A private cluster on a free port; trust auth for the superuser ``postgres``.

    PostgreSQL refuses to run as root, so under root it runs as the ``postgres`` user in
    a folder of its own under the system temp folder (pytest's are root-only).
    fsync is off: the tests kill processes, not the machine, and the page cache
    survives a killed process."""

    def __init__(self, port: int | None = None) -> None:
        bin_dir = postgres_bin_dir()
        assert bin_dir is not None, missing_servers()
        self.bin = bin_dir
        self.port = port or free_port()
        self.root = Path(tempfile.mkdtemp(prefix="seagrass-pg-"))
        self.data = self.root / "data"
        self.log = self.root / "server.log"
        self.user = "postgres" if os.geteuid() == 0 else None
        if self.user:
            shutil.chown(self.root, self.user, self.user)
        self._run(["initdb", "-D", str(self.data), "-U", "postgres", "--auth=trust", "-E", "UTF8",
                   "--no-sync", "--no-instructions"])  # fmt: skip

    def _run(self, argv: list[str], timeout_s: float = 60.0) -> None:
        done = subprocess.run(
            [str(self.bin / argv[0]), *argv[1:]],
            user=self.user,
            cwd=self.root,
            capture_output=True,
            text=True,
            timeout=timeout_s,
        )
        if done.returncode != 0:
            raise AssertionError(f"{' '.join(argv)} failed:\n{done.stdout}{done.stderr}")

    def url(self, database: str = "postgres") -> str:
        return f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/{database}"

    def start(self) -> None:
        options = (
            f"-p {self.port} -k {self.root} -c listen_addresses=127.0.0.1 -c fsync=off "
            "-c max_connections=200 -c shared_buffers=32MB"
        )
        self._run(["pg_ctl", "-D", str(self.data), "-l", str(self.log), "-o", options, "-w",
                   "-t", "60", "start"], timeout_s=70)  # fmt: skip

    def stop(self, mode: str = "fast") -> None:
        """``fast``: what a service stop does (backends are told to end); ``immediate``:
        a crash (recovery from the WAL at the next start)."""
        with contextlib.suppress(AssertionError):
            self._run(["pg_ctl", "-D", str(self.data), "-m", mode, "-w", "stop"])

    def create_database(self, name: str) -> str:
        import psycopg

        dsn = f"postgresql://postgres@127.0.0.1:{self.port}/postgres"
        with psycopg.connect(dsn, autocommit=True) as connection:
            connection.execute(f'CREATE DATABASE "{name}"')
        return self.url(name)

    def remove(self) -> None:
        self.stop("immediate")
        shutil.rmtree(self.root, ignore_errors=True)


# ------------------------------------------------------------------ Redis


class RedisServer:
    """``redis-server`` as the compose file runs it: AOF on, snapshots off."""

    def __init__(self, root: Path, port: int | None = None) -> None:
        self.root = root
        self.root.mkdir(parents=True, exist_ok=True)
        self.port = port or free_port()
        self.process: subprocess.Popen[bytes] | None = None

    def url(self, db: int = 0) -> str:
        return f"redis://127.0.0.1:{self.port}/{db}"

    def start(self) -> None:
        argv = ["redis-server", "--port", str(self.port), "--bind", "127.0.0.1",
                "--save", "", "--appendonly", "yes", "--dir", str(self.root),
                "--protected-mode", "no", "--logfile", str(self.root / "redis.log")]  # fmt: skip
        self.process = subprocess.Popen(argv, cwd=self.root, start_new_session=True)
        wait_until("redis-server answering", self.ping, 20, self.text)

    def text(self) -> str:
        log = self.root / "redis.log"
        return log.read_text(errors="replace") if log.exists() else ""

    def ping(self) -> bool:
        try:
            with socket.create_connection(("127.0.0.1", self.port), timeout=0.5) as sock:
                sock.sendall(b"PING\r\n")
                return sock.recv(16).startswith(b"+PONG")
        except OSError:
            return False

    def kill(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(signal.SIGKILL)
            self.process.wait(timeout=10)


# ------------------------------------------------------------------ seagrass processes


@dataclass
class Proc:
    name: str
    process: subprocess.Popen[bytes]
    log: Path

    def text(self) -> str:
        return self.log.read_text(errors="replace") if self.log.exists() else ""

    def alive(self) -> bool:
        return self.process.poll() is None

    def stop(self, grace_s: float = 10.0) -> None:
        if self.process.poll() is None:
            self.process.terminate()
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.process.wait(timeout=grace_s)
        # Children (API processes, pool processes) share the group; none may outlive us.
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.process.pid, signal.SIGKILL)
        self.process.wait(timeout=10)


def children(pid: int) -> list[int]:
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            if int(stat.rpartition(")")[2].split()[1]) == pid:
                found.append(int(entry.name))
    return sorted(found)


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def _socket_inodes(pid: int) -> set[str]:
    inodes = set()
    with contextlib.suppress(OSError):
        for fd in Path(f"/proc/{pid}/fd").iterdir():
            with contextlib.suppress(OSError):
                target = os.readlink(fd)
                if target.startswith("socket:["):
                    inodes.add(target[8:-1])
    return inodes


def _connection_inode(server_port: int, client_port: int) -> str | None:
    """The inode of the server's end of the loopback connection from ``client_port``."""
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with contextlib.suppress(OSError):
            for line in Path(table).read_text().splitlines()[1:]:
                parts = line.split()
                local, remote = parts[1], parts[2]
                if (
                    int(local.rsplit(":", 1)[1], 16) == server_port
                    and int(remote.rsplit(":", 1)[1], 16) == client_port
                ):
                    return parts[9]
    return None


@dataclass
class Production:
    """``seagrass serve`` (two API processes on one port) and ``seagrass worker``
    against a database and a broker; files in a local folder."""

    root: Path
    database_url: str
    broker_url: str
    api_processes: int = 2
    extra_env: dict[str, str] = field(default_factory=dict)
    port: int = field(default_factory=free_port)
    api: Proc | None = None
    worker: Proc | None = None

    @property
    def base(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def env(self) -> dict[str, str]:
        env = {k: v for k, v in os.environ.items() if not k.startswith("SEAGRASS_")}
        env.update(
            SEAGRASS_DATA_DIR=str(self.root / "data"),
            SEAGRASS_STORAGE_DIR=str(self.root / "data" / "files"),
            SEAGRASS_DATABASE_URL=self.database_url,
            SEAGRASS_BROKER_URL=self.broker_url,
            SEAGRASS_SECRET_KEY="production-test-key",
            SEAGRASS_EMBEDDED_WORKER="never",
            SEAGRASS_API_PROCESSES=str(self.api_processes),
            SEAGRASS_FRONTEND_DIR=str(self.root / "no-frontend"),
            SEAGRASS_LOG_LEVEL="WARNING",
            SEAGRASS_API_TORCH_THREADS="1",
            SEAGRASS_WORKER_TORCH_THREADS="1",
            SEAGRASS_DB_POOL_SIZE="5",
            SEAGRASS_DB_MAX_OVERFLOW="10",
            OMP_NUM_THREADS="1",
            PYTHONPATH=str(REPO_ROOT),
        )
        env.update(self.extra_env)
        return env

    def migrate(self) -> None:
        done = subprocess.run(
            [str(SEAGRASS_BIN), "db", "upgrade"],
            env=self.env(),
            cwd=self.root,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert done.returncode == 0, done.stdout + done.stderr

    def _start(self, name: str, argv: list[str]) -> Proc:
        log = self.root / f"{name}.log"
        with log.open("ab") as out:
            process = subprocess.Popen(
                argv,
                env=self.env(),
                cwd=self.root,
                stdout=out,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        return Proc(name, process, log)

    def start_api(self, timeout_s: float = 300.0) -> Proc:
        argv = [str(SEAGRASS_BIN), "serve", "--no-migrate", "--host", "127.0.0.1",
                "--port", str(self.port), "--workers", str(self.api_processes)]  # fmt: skip
        self.api = self._start("api", argv)
        api = self.api
        wait_until(
            f"{self.api_processes} API processes serving",
            lambda: api.alive() and len(self.serving_pids()) == self.api_processes,
            timeout_s,
            api.text,
        )
        return api

    def start_worker(self, queues: str = "cpu,inference,train", timeout_s: float = 300.0) -> Proc:
        argv = [str(SEAGRASS_BIN), "worker", "--queues", queues, "--concurrency", "1",
                "--hostname", f"production-{self.port}@%h"]  # fmt: skip
        self.worker = self._start("worker", argv)
        worker = self.worker
        wait_until("worker ready", lambda: "ready." in worker.text(), timeout_s, worker.text)
        return worker

    def healthy(self) -> bool:
        try:
            return httpx.get(f"{self.base}/healthz", timeout=2.0).status_code == 200
        except httpx.HTTPError:
            return False

    def api_pids(self) -> list[int]:
        """The API processes (uvicorn's workers), not multiprocessing's helpers."""
        assert self.api is not None
        return [
            pid
            for pid in children(self.api.process.pid)
            if "spawn_main" in _cmdline(pid) and "resource_tracker" not in _cmdline(pid)
        ]

    def serving_pids(self) -> list[int]:
        """The API processes that have finished starting (uvicorn says so in the log)."""
        assert self.api is not None
        text = self.api.text()
        return [pid for pid in self.api_pids() if f"Started server process [{pid}]" in text]

    def pid_serving(self, client: socket.socket, timeout_s: float = 10.0) -> int:
        """The API process that accepted ``client``'s connection."""
        client_port = client.getsockname()[1]
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            inode = _connection_inode(self.port, client_port)
            if inode is not None:
                for pid in self.api_pids():
                    if inode in _socket_inodes(pid):
                        return pid
            time.sleep(0.02)
        raise AssertionError(f"no API process holds the connection from port {client_port}")

    def stop(self) -> None:
        for proc in (self.worker, self.api):
            if proc is not None:
                proc.stop()

    def logs(self) -> str:
        return "\n".join(
            f"--- {proc.name}\n{proc.text()[-3000:]}" for proc in (self.api, self.worker) if proc
        )


@dataclass
class Seeded:
    token: str
    user_id: int
    project_id: int


def seed_project(database_url: str, rows: int = 2, cols: int = 3) -> Seeded:
    """A user with an API token and a project they administer (before the API starts,
    so it creates no first admin)."""
    from app.auth import service as auth_service
    from app.auth.models import Membership
    from app.db import create_db_engine, make_sessionmaker
    from app.projects.models import DEFAULT_CLASSES, DEFAULT_PROMPTS, Project

    engine = create_db_engine(database_url)
    try:
        with make_sessionmaker(engine)() as session:
            user = auth_service.create_user(
                session, "restart@example.org", "restart meadow 1", is_admin=True
            )
            _, token = auth_service.create_api_token(session, user, "restarts")
            project = Project(
                name="Restarts",
                classes=[dict(c) for c in DEFAULT_CLASSES],
                grid_rows=rows,
                grid_cols=cols,
                prompts=dict(DEFAULT_PROMPTS),
                created_by=user.id,
            )
            session.add(project)
            session.flush()
            session.add(Membership(project_id=project.id, user_id=user.id, role="admin"))
            session.commit()
            return Seeded(token=token, user_id=user.id, project_id=project.id)
    finally:
        engine.dispose()


@contextlib.contextmanager
def production_set(
    root: Path,
    cluster: PostgresCluster,
    redis: RedisServer,
    *,
    database: str,
    redis_db: int = 0,
    worker_queues: str | None = "cpu,inference,train",
    **extra_env: str,
) -> Iterator[tuple[Production, Seeded]]:
    """A migrated, seeded database on ``cluster``; the API and (unless
    ``worker_queues`` is empty) a worker for those queues running."""
    root.mkdir(parents=True, exist_ok=True)
    url = cluster.create_database(database)
    production = Production(root, url, redis.url(redis_db), extra_env=dict(extra_env))
    try:
        production.migrate()
        seeded = seed_project(url)
        production.start_api()
        if worker_queues:
            production.start_worker(worker_queues)
        yield production, seeded
    finally:
        production.stop()


def dump_on_failure(production: Production, *servers: Any) -> str:
    parts = [production.logs()]
    for server in servers:
        text = getattr(server, "text", None)
        if callable(text):
            parts.append(f"--- {type(server).__name__}\n{text()[-2000:]}")
        elif isinstance(getattr(server, "log", None), Path) and server.log.exists():
            parts.append(f"--- {type(server).__name__}\n{server.log.read_text()[-2000:]}")
    return "\n".join(parts)


__all__ = [
    "PostgresCluster",
    "Production",
    "RedisServer",
    "Seeded",
    "dump_on_failure",
    "free_port",
    "missing_servers",
    "production_set",
    "require_servers",
    "seed_project",
    "wait_until",
]
