"""Job benchmark (a script, not a test): per-job overhead and throughput of workers.

    .venv/bin/python bench/jobs.py                      # 500 jobs, Redis db 12 + embedded
    .venv/bin/python bench/jobs.py --jobs 200 --brokers embedded

Each job is a no-op-sized predict: the job row is created, the task goes through the
broker, a real worker process (``celery -A worker.celery_app worker``) marks it running
with heartbeat, resolves the project's active model version, finds no images to do,
and records the result; so what is measured is the machinery, not the model.

- overhead: jobs submitted one at a time, each waited for (submit to ``succeeded`` as
  seen by the submitter), with one worker process; p50 / p90 / mean in ms.
- throughput: all jobs submitted at once, jobs per second until the last one finished,
  with 1 and 2 worker processes (prefork pool, concurrency 1 and 2).

Target (issue 5): overhead under 50 ms per job on Redis. The database is a temporary
SQLite file (the embedded default); point SEAGRASS_BENCH_DATABASE_URL at PostgreSQL to
measure that instead.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))

from sqlalchemy import func, select  # noqa: E402
from sqlalchemy.orm import Session, sessionmaker  # noqa: E402

from app import migrate  # noqa: E402
from app.config import Settings  # noqa: E402
from app.db import create_db_engine, make_sessionmaker  # noqa: E402
from app.jobs import service as jobs  # noqa: E402
from app.jobs.models import FINISHED_STATES, Job  # noqa: E402
from app.models import load_all_models  # noqa: E402
from app.modelversions.models import ModelVersion  # noqa: E402
from app.projects.models import DEFAULT_CLASSES, Project  # noqa: E402
from app.queue import QueueClient, get_queue_client  # noqa: E402

POLL_S = 0.002


def seed(factory: sessionmaker[Session]) -> int:
    with factory() as session:
        project = Project(name="bench", classes=list(DEFAULT_CLASSES), prompts={})
        session.add(project)
        session.flush()
        # The row is enough: a job with no images never opens the file.
        session.add(
            ModelVersion(
                project_id=project.id, kind="seafeats", classes=[], status="active", file_key=None
            )
        )
        session.commit()
        return project.id


def start_workers(env: dict[str, str], concurrency: int, log: Path) -> subprocess.Popen[bytes]:
    argv = [
        sys.executable, "-m", "celery", "-A", "worker.celery_app", "worker",
        "--queues", "inference", "--pool", "prefork", "--concurrency", str(concurrency),
        "--loglevel", "WARNING", "--without-gossip", "--without-mingle", "--without-heartbeat",
    ]  # fmt: skip
    handle = log.open("wb")
    process = subprocess.Popen(
        argv, env=env, cwd=REPO_ROOT, stdout=handle, stderr=subprocess.STDOUT
    )
    return process


def wait_ready(queue: QueueClient, factory: sessionmaker[Session], project_id: int) -> None:
    """Ready when a first job goes through (the worker has booted and connected)."""
    job_id = submit(queue, factory, project_id)
    deadline = time.monotonic() + 120
    while state(factory, job_id) not in FINISHED_STATES:
        if time.monotonic() > deadline:
            raise SystemExit("worker did not start within 120 s")
        time.sleep(0.05)


def submit(queue: QueueClient, factory: sessionmaker[Session], project_id: int) -> int:
    with factory() as session:
        job = jobs.submit_job(
            session,
            queue,
            project_id=project_id,
            kind="predict",
            inputs={"image_ids": [], "skip_existing": True},
            user_id=None,
        )
        return job.id


def state(factory: sessionmaker[Session], job_id: int) -> str:
    with factory() as session:
        return str(session.scalar(select(Job.state).where(Job.id == job_id)))


def overhead(
    queue: QueueClient, factory: sessionmaker[Session], project_id: int, n: int
) -> list[float]:
    times = []
    for _ in range(n):
        started = time.perf_counter()
        job_id = submit(queue, factory, project_id)
        while True:
            current = state(factory, job_id)
            if current in FINISHED_STATES:
                break
            time.sleep(POLL_S)
        if current != "succeeded":
            raise SystemExit(f"job {job_id} ended {current}")
        times.append((time.perf_counter() - started) * 1000)
    return times


def split(factory: sessionmaker[Session], n: int) -> tuple[float, float]:
    """Median (created -> started, started -> finished) of the last ``n`` jobs, in ms."""
    with factory() as session:
        rows = list(session.scalars(select(Job).order_by(Job.id.desc()).limit(n)))
    queued = [(j.started_at - j.created_at).total_seconds() * 1000 for j in rows if j.started_at]
    ran = [
        (j.finished_at - j.started_at).total_seconds() * 1000
        for j in rows
        if j.started_at and j.finished_at
    ]
    return statistics.median(queued), statistics.median(ran)


def throughput(
    queue: QueueClient, factory: sessionmaker[Session], project_id: int, n: int
) -> float:
    started = time.perf_counter()
    ids = [submit(queue, factory, project_id) for _ in range(n)]
    low, high = min(ids), max(ids)
    while True:
        with factory() as session:
            done = session.scalar(
                select(func.count(Job.id)).where(
                    Job.id >= low, Job.id <= high, Job.state.in_([s.value for s in FINISHED_STATES])
                )
            )
        if done == n:
            break
        time.sleep(0.01)
    return n / (time.perf_counter() - started)


def run_broker(name: str, broker_url: str, database_url: str, root: Path, n: int) -> None:
    broker_dir = root / f"broker-{name}"
    settings = Settings(broker_url=broker_url, broker_dir=broker_dir)
    queue = get_queue_client(settings)
    factory = make_sessionmaker(create_db_engine(database_url))
    project_id = seed(factory)
    env = {k: v for k, v in os.environ.items() if not k.startswith("SEAGRASS_")}
    env.update(
        SEAGRASS_DATABASE_URL=database_url,
        SEAGRASS_STORAGE_DIR=str(root / "files"),
        SEAGRASS_BROKER_URL=broker_url,
        SEAGRASS_BROKER_DIR=str(broker_dir),
        SEAGRASS_BROKER_POLL_INTERVAL_S=os.environ.get("SEAGRASS_BROKER_POLL_INTERVAL_S", "0.01"),
        SEAGRASS_WORKER_TORCH_THREADS="1",
        PYTHONPATH=str(REPO_ROOT),
    )
    for concurrency in (1, 2):
        process = start_workers(env, concurrency, root / f"worker-{name}-{concurrency}.log")
        try:
            wait_ready(queue, factory, project_id)
            if concurrency == 1:
                times = overhead(queue, factory, project_id, n)
                quantiles = statistics.quantiles(times, n=10)
                queued, ran = split(factory, n)
                print(
                    f"{name:9s}   of which: created->started p50 {queued:6.1f} ms,"
                    f" started->finished p50 {ran:6.1f} ms (database timestamps)",
                    flush=True,
                )
                print(
                    f"{name:9s} overhead per job, 1 worker: p50 {statistics.median(times):6.1f} ms"
                    f"  p90 {quantiles[8]:6.1f} ms  mean {statistics.fmean(times):6.1f} ms"
                    f"  ({n} jobs one at a time)",
                    flush=True,
                )
            rate = throughput(queue, factory, project_id, n)
            print(
                f"{name:9s} throughput, {concurrency} worker process(es): {rate:7.1f} jobs/s"
                f"  ({n} jobs submitted at once)",
                flush=True,
            )
        finally:
            process.terminate()
            try:
                process.wait(timeout=15)
            except subprocess.TimeoutExpired:
                process.kill()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--jobs", type=int, default=500)
    parser.add_argument("--brokers", default="redis,embedded")
    parser.add_argument("--redis-url", default="redis://127.0.0.1:6379/12")
    args = parser.parse_args()
    load_all_models()
    with tempfile.TemporaryDirectory(prefix="seagrass-bench-jobs-") as tmp:
        root = Path(tmp)
        database_url = (
            os.environ.get("SEAGRASS_BENCH_DATABASE_URL") or f"sqlite:///{root / 'bench.db'}"
        )
        migrate.upgrade(database_url)
        print(f"database: {database_url.split('@')[-1]}  cpus: {os.cpu_count()}", flush=True)
        for name in args.brokers.split(","):
            if name == "redis":
                import redis

                redis.Redis.from_url(args.redis_url).flushdb()
                run_broker("redis", args.redis_url, database_url, root, args.jobs)
            elif name == "embedded":
                run_broker("embedded", "", database_url, root, args.jobs)
            else:
                raise SystemExit(f"unknown broker {name!r}; use redis and/or embedded")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
