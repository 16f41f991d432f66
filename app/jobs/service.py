"""Job lifecycle: submit, cancel, retry, list, and the worker side (begin, progress,
heartbeat, finish) plus the reaper that fails jobs whose worker died.

The database row is the only source of truth. Every state change after submission is
a conditional update (``WHERE state = 'running' AND attempts = n``), so a job that the
reaper already failed, or that a user cancelled, is never flipped back by a late worker.
"""

from __future__ import annotations

import datetime as dt
import logging
import os
import socket
import threading
import time
import traceback
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from sqlalchemy import func, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from app.config import Settings, get_settings
from app.db import utcnow
from app.jobs.models import FINISHED_STATES, Job, JobKind, JobState, inputs_key
from app.queue import QueueClient, QueueUnavailable

log = logging.getLogger(__name__)

TASK_NAMES: dict[str, str] = {kind.value: f"seagrass.{kind.value}" for kind in JobKind}

# Kinds that may run only once at a time per project, keyed by what they produce.
EXCLUSIVE_KINDS: dict[str, str] = {
    JobKind.pseudo_label.value: "pseudo_label",
    JobKind.pretrain_simclr.value: "simclr",
    JobKind.train_seafeats.value: "seafeats",
    JobKind.train_seaclip.value: "seaclip",
    JobKind.train.value: "train",
}

# How often progress reports reach the database (the cancel flag is read every time).
PROGRESS_WRITE_INTERVAL_S = 0.5


class JobError(Exception):
    """Base of the job service's errors; ``status`` is the HTTP status the API answers."""

    status = 400

    def __init__(self, detail: str) -> None:
        super().__init__(detail)
        self.detail = detail


class JobNotFound(JobError):
    status = 404


class JobConflict(JobError):
    """A second training job of the same kind for the same project."""

    status = 409

    def __init__(self, detail: str, existing: Job) -> None:
        super().__init__(detail)
        self.existing = existing


class JobStateError(JobError):
    status = 409


class JobCancelled(Exception):
    """Raised inside a running job when its cancel flag is set."""


def worker_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def exclusive_key(project_id: int, kind: str) -> str | None:
    target = EXCLUSIVE_KINDS.get(kind)
    return None if target is None else f"{project_id}:{target}"


# ------------------------------------------------------------------ API side


def get_job(session: Session, job_id: int, project_id: int | None = None) -> Job:
    job = session.get(Job, job_id)
    if job is None or (project_id is not None and job.project_id != project_id):
        raise JobNotFound(f"job {job_id} not found")
    return job


def list_jobs(
    session: Session,
    project_id: int,
    states: Sequence[str] = (),
    kinds: Sequence[str] = (),
    limit: int = 100,
    before_id: int | None = None,
) -> list[Job]:
    query = select(Job).where(Job.project_id == project_id)
    if states:
        query = query.where(Job.state.in_(list(states)))
    if kinds:
        query = query.where(Job.kind.in_(list(kinds)))
    if before_id is not None:
        query = query.where(Job.id < before_id)
    return list(session.scalars(query.order_by(Job.id.desc()).limit(limit)))


def jobs_changed_since(
    session: Session, project_id: int, since: dt.datetime | None, limit: int = 200
) -> list[Job]:
    """Jobs of a project updated after ``since`` (all recent ones when None), oldest first."""
    query = select(Job).where(Job.project_id == project_id)
    if since is not None:
        query = query.where(Job.updated_at > since)
    else:
        query = query.order_by(Job.id.desc()).limit(limit)
        return sorted(session.scalars(query), key=lambda j: (j.updated_at, j.id))
    return list(session.scalars(query.order_by(Job.updated_at, Job.id).limit(limit)))


def jobs_version(session: Session, project_id: int) -> str:
    """A cheap fingerprint of a project's jobs, for ETags."""
    count, latest, top = session.execute(
        select(func.count(Job.id), func.max(Job.updated_at), func.max(Job.id)).where(
            Job.project_id == project_id
        )
    ).one()
    latest_s = latest.isoformat() if isinstance(latest, dt.datetime) else str(latest)
    return f"{count}-{top}-{latest_s}"


def identical_job(
    session: Session, project_id: int, kind: str, inputs: dict[str, Any]
) -> Job | None:
    """A queued or running job of the project with the same kind and inputs."""
    for job in session.scalars(
        select(Job).where(
            Job.project_id == project_id,
            Job.kind == kind,
            Job.inputs_key == inputs_key(inputs),
            Job.state.in_((JobState.queued.value, JobState.running.value)),
        )
    ):
        if (job.inputs or {}) == inputs:
            return job
    return None


def submit_job(
    session: Session,
    queue: QueueClient,
    *,
    project_id: int,
    kind: str,
    inputs: dict[str, Any],
    user_id: int | None,
    retry_of: int | None = None,
) -> Job:
    """Create the job row and enqueue its task.

    Raises JobConflict when an identical job (same kind and inputs) or a job of the same
    exclusive kind is queued or running for the project, and QueueUnavailable (after
    recording the job as failed) when the broker is down.
    """
    twin = identical_job(session, project_id, kind, inputs)
    if twin is not None:
        raise JobConflict(
            f"an identical {kind} job (#{twin.id}, {twin.state}) is already {twin.state} for "
            "this project; wait for it to finish or cancel it",
            twin,
        )
    job = create_job(
        session,
        project_id=project_id,
        kind=kind,
        inputs=inputs,
        user_id=user_id,
        retry_of=retry_of,
    )
    try:
        queue.send(TASK_NAMES[kind], {"job_id": job.id}, str(job.celery_task_id))
    except QueueUnavailable as exc:
        _finish(session, job, JobState.failed, error=f"not queued: {exc.detail}")
        raise
    return job


def create_job(
    session: Session,
    *,
    project_id: int,
    kind: str,
    inputs: dict[str, Any],
    user_id: int | None,
    retry_of: int | None = None,
    message: str = "waiting for a worker",
) -> Job:
    """Add a queued job row without sending its task (a chain runs its steps itself).

    Raises JobConflict when a job of the same exclusive kind is queued or running."""
    if kind not in TASK_NAMES:
        raise JobError(f"unknown job kind {kind!r}; expected one of {', '.join(TASK_NAMES)}")
    key = exclusive_key(project_id, kind)
    job = Job(
        project_id=project_id,
        kind=kind,
        state=JobState.queued.value,
        inputs=inputs,
        inputs_key=inputs_key(inputs),
        created_by=user_id,
        celery_task_id=str(uuid.uuid4()),
        exclusive_key=key,
        retry_of=retry_of,
        message=message,
    )
    session.add(job)
    try:
        session.commit()
    except IntegrityError:
        session.rollback()
        existing = session.scalars(select(Job).where(Job.exclusive_key == key)).first()
        if existing is None:  # it finished in between; one more try is enough
            session.add(job)
            session.commit()
        else:
            raise JobConflict(
                f"a {existing.kind} job (#{existing.id}, {existing.state}) is already "
                f"{'running' if existing.state == 'running' else 'queued'} for this project; "
                "wait for it to finish or cancel it",
                existing,
            ) from None
    return job


def cancel_job(session: Session, job: Job) -> Job:
    """Queued jobs are cancelled at once; running ones stop at their next batch."""
    if job.state in FINISHED_STATES:
        raise JobStateError(f"job {job.id} is already {job.state}")
    if job.state == JobState.queued.value:
        _finish(session, job, JobState.cancelled, message="cancelled before it started")
        return job
    job.cancel_requested = True
    job.message = "cancelling"
    job.updated_at = utcnow()
    session.commit()
    return job


def retry_job(session: Session, queue: QueueClient, job: Job, user_id: int | None) -> Job:
    if job.state not in (JobState.failed.value, JobState.cancelled.value):
        raise JobStateError(
            f"only failed or cancelled jobs can be retried; job {job.id} is {job.state}"
        )
    if (job.result or {}).get("retryable") is False:
        raise JobStateError(
            f"job {job.id} cannot succeed by running it again: {job.message or job.error}"
        )
    return submit_job(
        session,
        queue,
        project_id=job.project_id,
        kind=job.kind,
        inputs=dict(job.inputs or {}),
        user_id=user_id,
        retry_of=job.id,
    )


def fail_abandoned(session: Session, job: Job, reason: str) -> None:
    """Fail a job whose runner is known to be gone (its chain restarted it)."""
    _finish(session, job, JobState.failed, error=reason)


def _finish(
    session: Session,
    job: Job,
    state: JobState,
    *,
    error: str | None = None,
    message: str | None = None,
    result: dict[str, Any] | None = None,
) -> None:
    now = utcnow()
    job.state = state.value
    job.finished_at = now
    job.updated_at = now
    job.exclusive_key = None
    job.eta_at = None
    if error is not None:
        job.error = error
        job.message = error.splitlines()[0][:2000] if error else ""
    if message is not None:
        job.message = message
    if result is not None:
        job.result = result
    if state == JobState.succeeded:
        job.progress = 1.0
    session.commit()


# ------------------------------------------------------------------ reaper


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


# ------------------------------------------------------------------ worker side


# An ETA needs this much measured progress behind it, or it is noise.
ETA_MIN_PROGRESS = 0.01


def remaining_seconds(
    origin: tuple[float, float] | None, now: float, fraction: float
) -> float | None:
    """Seconds left at the rate measured since ``origin``; None while too little is known."""
    if origin is None or fraction >= 1.0:
        return None
    started, at_start = origin
    done, spent = fraction - at_start, now - started
    if done < ETA_MIN_PROGRESS or spent <= 0.0:
        return None
    return spent * (1.0 - fraction) / done


@dataclass
class JobHandle:
    """What a running job's code gets: progress reports and the cancel check.

    Progress goes through its own short sessions so the job's work session commits only
    its results, all at once, at the end.
    """

    job_id: int
    attempt: int
    factory: sessionmaker[Session]
    started: float = field(default_factory=time.monotonic)
    cancelled: threading.Event = field(default_factory=threading.Event)
    _last_write: float = 0.0
    _last_stage: str = ""
    _last_fraction: float = 0.0
    # Where measured progress began (monotonic time, fraction): the first report past
    # zero. The ETA extrapolates from there, so set-up before the first step (decoding,
    # loading) does not distort the rate of the steps that remain.
    _origin: tuple[float, float] | None = None
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def check_cancel(self) -> None:
        """Raise JobCancelled when the job's cancel flag is set (one small query)."""
        if self.cancelled.is_set():
            raise JobCancelled()
        with self.factory() as session:
            flag = session.scalar(select(Job.cancel_requested).where(Job.id == self.job_id))
        if flag:
            self.cancelled.set()
            raise JobCancelled()

    def report(self, fraction: float, stage: str, message: str = "", force: bool = False) -> None:
        """Record progress (throttled) and raise JobCancelled if cancellation was asked."""
        self.check_cancel()
        fraction = float(min(1.0, max(0.0, fraction)))
        now = time.monotonic()
        with self._lock:
            due = (
                force
                or stage != self._last_stage
                or now - self._last_write >= PROGRESS_WRITE_INTERVAL_S
            )
            if not due:
                return
            # Progress never runs backwards within a stage. A stage that starts the scale
            # again (a trainer's set-up reports its own 0-1 before the epochs do) starts
            # the measured rate again too.
            if stage == self._last_stage:
                fraction = max(fraction, self._last_fraction)
            elif fraction < self._last_fraction:
                self._origin = None
            self._last_write = now
            self._last_stage = stage
            self._last_fraction = fraction
            if self._origin is None and fraction > 0.0:
                self._origin = (now, fraction)
            origin = self._origin
        seconds_left = remaining_seconds(origin, now, fraction)
        eta = None if seconds_left is None else utcnow() + dt.timedelta(seconds=seconds_left)
        with self.factory() as session:
            session.execute(
                update(Job)
                .where(
                    Job.id == self.job_id,
                    Job.state == JobState.running.value,
                    Job.attempts == self.attempt,
                )
                .values(
                    progress=fraction,
                    stage=stage[:64],
                    message=message[:2000],
                    eta_at=eta,
                    heartbeat_at=utcnow(),
                    updated_at=utcnow(),
                )
            )
            session.commit()

    def heartbeat(self) -> None:
        with self.factory() as session:
            row = session.execute(
                update(Job)
                .where(
                    Job.id == self.job_id,
                    Job.state == JobState.running.value,
                    Job.attempts == self.attempt,
                )
                .values(heartbeat_at=utcnow())
                .returning(Job.cancel_requested)
            ).first()
            session.commit()
        if row is not None and row[0]:
            self.cancelled.set()


class _Heartbeat:
    """A daemon thread that keeps the job's heartbeat fresh while its code runs; it dies
    with the process, which is how the reaper learns that a worker was killed."""

    def __init__(self, handle: JobHandle, interval_s: float) -> None:
        self.handle = handle
        self.interval_s = interval_s
        self._stop = threading.Event()
        self._thread = threading.Thread(
            target=self._run, name=f"heartbeat-{handle.job_id}", daemon=True
        )

    def __enter__(self) -> _Heartbeat:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5)

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            try:
                self.handle.heartbeat()
            except Exception:
                log.exception("heartbeat for job %s failed", self.handle.job_id)


JobFunction = Callable[[Session, Job, JobHandle], dict[str, Any]]


def begin_job(session: Session, job_id: int, settings: Settings) -> Job | None:
    """Move a delivered job to running; None when it must not run (finished, cancelled,
    deleted, or lost its worker too often)."""
    job = session.get(Job, job_id, with_for_update=True)
    if job is None:
        log.warning("job %s does not exist; dropping its message", job_id)
        return None
    if job.state in FINISHED_STATES:
        log.info("job %s is already %s; ignoring a re-delivery", job_id, job.state)
        session.rollback()
        return None
    if job.cancel_requested:
        _finish(session, job, JobState.cancelled, message="cancelled before it started")
        return None
    if job.state == JobState.running.value:
        # Re-delivered after its worker died (reject_on_worker_lost): run it again, a
        # bounded number of times.
        if job.attempts >= settings.job_max_attempts:
            _finish(
                session,
                job,
                JobState.failed,
                error=f"the worker was lost {job.attempts} times while running this job; giving up",
            )
            return None
        log.warning("job %s re-delivered after worker loss (attempt %s)", job_id, job.attempts + 1)
    now = utcnow()
    job.state = JobState.running.value
    job.attempts = (job.attempts or 0) + 1
    job.started_at = now
    job.heartbeat_at = now
    job.updated_at = now
    job.progress = 0.0
    job.stage = "starting"
    job.message = ""
    job.error = None
    job.worker = worker_name()
    session.commit()
    return job


def run_job(
    factory: sessionmaker[Session],
    job_id: int,
    function: JobFunction,
    settings: Settings,
) -> str:
    """Run ``function`` as job ``job_id``: the whole worker-side lifecycle. Returns the
    final state (or "skipped")."""
    with factory() as session:
        try:
            job = begin_job(session, job_id, settings)
        except Exception as exc:
            # Never leave a delivered job queued forever because starting it broke.
            session.rollback()
            log.error("job %s could not start:\n%s", job_id, traceback.format_exc())
            failed = session.get(Job, job_id)
            if failed is not None and failed.state not in FINISHED_STATES:
                _finish(
                    session,
                    failed,
                    JobState.failed,
                    error=f"could not start: {describe_error(exc)}",
                )
            return "failed"
        if job is None:
            return "skipped"
        handle = JobHandle(job_id=job.id, attempt=job.attempts, factory=factory)
        state, error, message, result = JobState.failed, None, None, None
        with _Heartbeat(handle, settings.job_heartbeat_s):
            try:
                result = function(session, job, handle)
                state = JobState.succeeded
            except JobCancelled:
                state, message = JobState.cancelled, "cancelled"
            except Exception as exc:
                from ml.errors import TrainingCancelled

                if isinstance(exc, TrainingCancelled):
                    state, message = JobState.cancelled, "cancelled"
                else:
                    state, error = JobState.failed, describe_error(exc)
                    if getattr(exc, "retryable", True) is False:
                        # Running it again cannot help (e.g. missing weights): no Retry.
                        result = {"retryable": False}
                    log.error("job %s failed:\n%s", job_id, traceback.format_exc())
        return _complete(
            session, job_id, handle, state, error=error, message=message, result=result
        )


def describe_error(exc: BaseException) -> str:
    from ml.errors import SeagrassError

    if isinstance(exc, SeagrassError):
        return str(exc) or type(exc).__name__
    if type(exc).__name__ == "SoftTimeLimitExceeded":
        return "the job ran past its time limit (SEAGRASS_TASK_SOFT_TIME_LIMIT_S)"
    return f"{type(exc).__name__}: {exc}"


def _complete(
    session: Session,
    job_id: int,
    handle: JobHandle,
    state: JobState,
    *,
    error: str | None,
    message: str | None,
    result: dict[str, Any] | None,
) -> str:
    """Commit the job's results with its final state, or throw them away when the job
    was reaped, cancelled or taken over meanwhile."""
    try:
        job = session.get(Job, job_id, with_for_update=True, populate_existing=True)
    except Exception:
        session.rollback()
        job = session.get(Job, job_id, with_for_update=True, populate_existing=True)
    if job is None or job.state != JobState.running.value or job.attempts != handle.attempt:
        session.rollback()
        log.warning("job %s changed while it ran; its outcome %s is discarded", job_id, state)
        return "discarded"
    if state == JobState.succeeded and job.cancel_requested:
        # Asked to stop after the last batch: honour it and keep nothing.
        session.rollback()
        job = session.get(Job, job_id, with_for_update=True, populate_existing=True)
        assert job is not None
        state, message, result = JobState.cancelled, "cancelled", None
    if state != JobState.succeeded:
        # The work session may hold half-made rows; none of it may be committed.
        session.rollback()
        job = session.get(Job, job_id, with_for_update=True, populate_existing=True)
        assert job is not None
    _finish(session, job, state, error=error, message=message, result=result)
    if state == JobState.succeeded and not job.message:
        job.message = "done"
        session.commit()
    return state.value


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
                reaper = Reaper(app.state.sessionmaker, get_settings())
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
