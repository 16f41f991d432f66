"""The reaper: fails running jobs whose worker stopped sending heartbeats (it was killed
or lost), so a job never stays "running" forever. It runs in the API process
(``install_reaper``) and once at each worker's start."""

from __future__ import annotations

import datetime as dt
import logging
import threading
from typing import Any

from sqlalchemy import func, select, update
from sqlalchemy.orm import Session, sessionmaker

from app.config import Settings
from app.db import utcnow
from app.jobs.models import Job, JobState

log = logging.getLogger(__name__)


def reap_stale_jobs(
    session: Session, stale_after_s: float, now: dt.datetime | None = None
) -> list[int]:
    """Fail running jobs whose heartbeat is older than ``stale_after_s``; return their ids."""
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
    reaped: list[int] = []
    for job in stale:
        last = job.heartbeat_at or job.started_at or job.created_at
        silent = (now - last).total_seconds()
        reason = (
            f"the worker ({job.worker or 'unknown'}) stopped sending heartbeats "
            f"{silent:.0f}s ago (limit {stale_after_s:.0f}s): it was killed or lost; "
            "retry the job"
        )
        # Conditional on the state we saw, so a job finishing right now is left alone.
        done = session.execute(
            update(Job)
            .where(
                Job.id == job.id, Job.state == JobState.running.value, Job.attempts == job.attempts
            )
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
        if getattr(done, "rowcount", 0):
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
                    reap_stale_jobs(session, self.settings.job_stale_after_s)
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
