"""The reaper: running jobs whose worker stopped sending heartbeats (it was killed or
lost) go back in the queue, a bounded number of times, or fail with the reason, so a
job never stays "running" forever. It runs in the API process
(``install_reaper``) and once at each worker's start."""

from __future__ import annotations

import datetime as dt
import logging
import threading
import uuid
from typing import Any

from sqlalchemy import func, select, update
from sqlalchemy.orm import Session, sessionmaker

from app.config import Settings
from app.db import utcnow
from app.jobs.kinds import JOB_KINDS, JobKind, TaskPayload
from app.jobs.models import Job, JobState
from app.jobs.service import finish_job
from app.queue import QueueClient, QueueUnavailable, get_queue_client

log = logging.getLogger(__name__)


def _requeue(session: Session, job: Job, now: dt.datetime, reason: str) -> str | None:
    """Put a lost job back in the queue (conditional, like every state change) under a
    new task id, so the lost worker's message, should the broker hand it back later, is
    dropped; return that id, or None when the job changed meanwhile."""
    task_id = str(uuid.uuid4())
    done = session.execute(
        update(Job)
        .where(Job.id == job.id, Job.state == JobState.running.value, Job.attempts == job.attempts)
        .values(
            state=JobState.queued.value,
            celery_task_id=task_id,
            message=reason,
            stage="queued again",
            heartbeat_at=None,
            eta_at=None,
            updated_at=now,
        )
    )
    session.commit()
    return task_id if getattr(done, "rowcount", 0) else None


def _fail(session: Session, job: Job, now: dt.datetime, reason: str) -> bool:
    done = session.execute(
        update(Job)
        .where(Job.id == job.id, Job.state == JobState.running.value, Job.attempts == job.attempts)
        .values(
            state=JobState.failed.value,
            error=reason,
            message=reason,
            finished_at=now,
            updated_at=now,
            exclusive_key=None,
            eta_at=None,
        )
    )
    session.commit()
    return bool(getattr(done, "rowcount", 0))


def reap_stale_jobs(
    session: Session,
    stale_after_s: float,
    now: dt.datetime | None = None,
    *,
    queue: QueueClient | None = None,
    max_attempts: int = 0,
) -> list[int]:
    """Deal with running jobs whose heartbeat is older than ``stale_after_s``; return
    their ids. With a ``queue``, one lost fewer than ``max_attempts`` times goes back in
    the queue (a training then goes on from its last saved epoch); otherwise, or when
    the queue does not answer, it fails with the reason."""
    now = now or utcnow()
    cutoff = now - dt.timedelta(seconds=stale_after_s)
    stale = list(
        session.scalars(
            select(Job).where(
                Job.state == JobState.running.value,
                func.coalesce(Job.heartbeat_at, Job.started_at, Job.created_at) < cutoff,
            )
        )
    )
    # A Train chain runs its steps as jobs in its own process; the chain restarts a lost
    # step itself, so a step is never queued on its own.
    chains = set(
        session.scalars(
            select(Job.worker).where(
                Job.state == JobState.running.value, Job.kind == JobKind.train.value
            )
        )
    )
    reaped: list[int] = []
    for job in stale:
        last = job.heartbeat_at or job.started_at or job.created_at
        silent = (now - last).total_seconds()
        lost = (
            f"the worker ({job.worker or 'unknown'}) stopped sending heartbeats "
            f"{silent:.0f}s ago (limit {stale_after_s:.0f}s): it was killed or lost"
        )
        step = job.kind != JobKind.train.value and job.worker in chains
        attempts = job.attempts or 0
        if queue is not None and not step and attempts < max_attempts:
            reason = f"{lost}; queued again (attempt {attempts + 1} of {max_attempts} comes next)"
            task_id = _requeue(session, job, now, reason)
            if task_id is not None:
                reaped.append(job.id)
                log.warning("requeued job %s: %s", job.id, reason)
                try:
                    payload = TaskPayload(job_id=job.id).model_dump()
                    queue.send(JOB_KINDS[job.kind].task_name, payload, task_id)
                except QueueUnavailable as exc:
                    row = session.get(Job, job.id, populate_existing=True)
                    if row is not None and row.state == JobState.queued.value:
                        finish_job(
                            session,
                            row,
                            JobState.failed,
                            error=f"{lost}; not queued again: {exc.detail}",
                        )
            continue
        if step:
            reason = f"{lost}; the Train chain restarts this step when it runs again"
        elif attempts >= max_attempts > 0:
            reason = f"{lost}, {attempts} times; giving up: retry the job"
        else:
            reason = f"{lost}; retry the job"
        # Conditional on the state we saw, so a job finishing right now is left alone.
        if _fail(session, job, now, reason):
            reaped.append(job.id)
            log.warning("reaped job %s: %s", job.id, reason)
    session.commit()
    return reaped


class Reaper:
    """Runs ``reap_stale_jobs`` every ``interval_s`` in a daemon thread (API process)."""

    def __init__(self, factory: sessionmaker[Session], settings: Settings) -> None:
        self.factory = factory
        self.settings = settings
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="job-reaper", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)

    def _run(self) -> None:
        while not self._stop.wait(self.settings.reaper_interval_s):
            try:
                with self.factory() as session:
                    reap_stale_jobs(
                        session,
                        self.settings.job_stale_after_s,
                        queue=get_queue_client(self.settings),
                        max_attempts=self.settings.job_max_attempts,
                    )
            except Exception:  # the reaper must outlive a database hiccup
                log.exception("job reaper failed")


def install_reaper(app: Any) -> None:
    """Run the reaper in the API process while ``app`` is up (startup/shutdown hooks).

    One reaper per app however many lifespans overlap (tests open several clients on
    one app): the last shutdown stops it; before, each startup replaced the one to stop
    and the others ran on after their database was gone.
    """
    lock = threading.Lock()
    running: list[Reaper] = []
    users = [0]

    def start() -> None:
        with lock:
            users[0] += 1
            if not running:
                reaper = Reaper(app.state.sessionmaker, app.state.settings)
                app.state.job_reaper = reaper
                running.append(reaper)
                reaper.start()

    def stop() -> None:
        with lock:
            users[0] -= 1
            if users[0] > 0 or not running:
                return
            reaper = running.pop()
        reaper.stop()

    app.router.on_startup.append(start)
    app.router.on_shutdown.append(stop)
