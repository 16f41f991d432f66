"""A real Celery worker subprocess for the job tests, its environment, and a poll for a
job's state."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from sqlalchemy.orm import Session, sessionmaker

from app.jobs.models import Job
from app.worker_cli import worker_command

REPO_ROOT = Path(__file__).resolve().parents[2]


def worker_env(
    database_url: str, storage_dir: Path, broker_url: str, broker_dir: Path, **extra: str
) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("SEAGRASS_")}
    env.update(
        SEAGRASS_DATA_DIR=str(storage_dir.parent),
        SEAGRASS_DATABASE_URL=database_url,
        SEAGRASS_STORAGE_DIR=str(storage_dir),
        SEAGRASS_BROKER_URL=broker_url,
        SEAGRASS_BROKER_DIR=str(broker_dir),
        SEAGRASS_WORKER_TORCH_THREADS="1",
        SEAGRASS_JOB_HEARTBEAT_S="0.5",
        SEAGRASS_JOB_STALE_AFTER_S="3",
        SEAGRASS_BROKER_POLL_INTERVAL_S="0.02",
        PYTHONPATH=str(REPO_ROOT),
        OMP_NUM_THREADS="1",
    )
    env.update(extra)
    return env


class WorkerProcess:
    """A real ``celery -A worker.celery_app worker`` subprocess, ready when it says so."""

    def __init__(
        self,
        env: dict[str, str],
        log_path: Path,
        pool: str = "solo",
        concurrency: int = 1,
        queues: str = "cpu,train,inference",
    ) -> None:
        self.log_path = log_path
        self.log = log_path.open("wb")
        # The same argv ``seagrass worker`` runs, without Celery's own heartbeats.
        hostname = f"test-{os.getpid()}-{time.monotonic_ns()}@%h"
        argv = worker_command(queues.split(","), concurrency, pool, hostname=hostname)
        argv.append("--without-heartbeat")
        self.process = subprocess.Popen(
            argv,
            env=env,
            cwd=REPO_ROOT,
            stdout=self.log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )

    def text(self) -> str:
        return self.log_path.read_text(errors="replace")

    def wait_ready(self, timeout_s: float = 60.0) -> WorkerProcess:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if "ready." in self.text():
                return self
            if self.process.poll() is not None:
                self.stop()
                raise AssertionError(f"worker exited early:\n{self.text()[-3000:]}")
            time.sleep(0.05)
        # Nobody else holds this process yet: a failed start must not leave it running.
        self.stop()
        raise AssertionError(f"worker not ready after {timeout_s}s:\n{self.text()[-3000:]}")

    def kill(self) -> None:
        if self.process.poll() is None:
            os.killpg(self.process.pid, signal.SIGKILL)
            self.process.wait(timeout=10)

    def stop(self, grace_s: float = 3.0) -> None:
        """Warm shutdown (SIGTERM), killed if it takes longer than ``grace_s``."""
        if self.process.poll() is None:
            os.killpg(self.process.pid, signal.SIGTERM)
            try:
                self.process.wait(timeout=grace_s)
            except subprocess.TimeoutExpired:
                self.kill()
        if not self.log.closed:
            self.log.close()

    def discard(self) -> None:
        """Kill it and close its log: for teardown, where nothing checks how it stops
        and a warm shutdown only costs seconds of waiting for Celery's loop."""
        self.kill()
        self.stop()


def wait_for(
    factory: sessionmaker[Session],
    job_id: int,
    done: Callable[[Any], bool],
    timeout_s: float = 60.0,
    on_poll: Callable[[Any], None] | None = None,
    worker: WorkerProcess | None = None,
) -> Any:
    """Poll the job row until ``done(job)``; returns the job."""
    deadline = time.monotonic() + timeout_s
    while True:
        with factory() as session:
            job = session.get(Job, job_id)
            assert job is not None
            if on_poll is not None:
                on_poll(job)
            if done(job):
                return job
        if time.monotonic() > deadline:
            tail = worker.text()[-4000:] if worker is not None else ""
            raise AssertionError(f"job {job_id} stuck in {job.state} ({job.message}){tail}")
        time.sleep(0.05)
