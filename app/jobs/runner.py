"""The worker side of a job: its task's message checked, the move to running, the
heartbeat, progress and cancellation, the kind's parameters checked, the runner (from
the job-kind registry), the final state and what follows it.

Every state change is a conditional update (``WHERE state = 'running' AND attempts =
n``), so a job that the reaper already failed, or that a user cancelled, is never
flipped back by a late worker.
"""

from __future__ import annotations

import datetime as dt
import logging
import os
import socket
import threading
import time
import traceback
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, cast

from pydantic import ValidationError
from sqlalchemy import select, update
from sqlalchemy.orm import Session, sessionmaker

from app.config import Settings
from app.db import utcnow
from app.deps import MAX_DB_ID
from app.jobs.eta import remaining_seconds
from app.jobs.kinds import JobKindSpec, TaskPayload, get_job_kind, load
from app.jobs.models import FINISHED_STATES, Job, JobState
from app.jobs.params import describe_invalid
from app.jobs.service import JobCancelled, finish_job
from ml.errors import SeagrassError, TrainingCancelled

log = logging.getLogger(__name__)

# How often progress reports reach the database (the cancel flag is read every time).
PROGRESS_WRITE_INTERVAL_S = 0.5


def worker_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


@dataclass
class JobHandle:
    """What a running job's code gets: progress reports and the cancel check.

    Progress goes through its own short sessions so the job's work session commits only
    its results, all at once, at the end.
    """

    job_id: int
    attempt: int
    factory: sessionmaker[Session]
    # The worker's settings: what the job's runner and the flows it calls read.
    settings: Settings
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
    # Told each fraction written: a chain's step reports its progress to its chain.
    on_progress: Callable[[float], None] | None = None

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
        if self.on_progress is not None:
            self.on_progress(fraction)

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
        # No row: the job is no longer this attempt's (reaped, queued again, taken over),
        # so this run stops at its next check; its outcome would be discarded anyway.
        if row is None or row[0]:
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
# Called with (session factory, job id, refresh=...) after a job finished.
FollowUp = Callable[..., object]


def runner_of(spec: JobKindSpec) -> JobFunction:
    return cast(JobFunction, load(spec.runner))


def follow_up_of(spec: JobKindSpec) -> FollowUp | None:
    return None if spec.follows is None else cast(FollowUp, load(spec.follows))


def begin_job(
    session: Session, job_id: int, settings: Settings, task_id: str | None = None
) -> Job | None:
    """Move a delivered job to running; None when it must not run (finished, cancelled,
    deleted, lost its worker too often, or ``task_id`` names a stale message)."""
    job = session.get(Job, job_id, with_for_update=True)
    if job is None:
        log.warning("job %s does not exist; dropping its message", job_id)
        return None
    if job.state in FINISHED_STATES:
        log.info("job %s is already %s; ignoring a re-delivery", job_id, job.state)
        session.rollback()
        return None
    if task_id is not None and job.celery_task_id and task_id != job.celery_task_id:
        # The job was queued again (by the reaper or a restore) under a new task id; the
        # old message (a broker handing back a dead worker's task late) must not start a
        # second run beside the new one.
        log.warning("job %s: dropping stale task message %s", job_id, task_id)
        session.rollback()
        return None
    if job.cancel_requested:
        finish_job(session, job, JobState.cancelled, message="cancelled before it started")
        return None
    if job.state == JobState.running.value:
        # Re-delivered after its worker died (reject_on_worker_lost): run it again, a
        # bounded number of times.
        if job.attempts >= settings.job_max_attempts:
            finish_job(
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
    job.message = (
        f"attempt {job.attempts} of {settings.job_max_attempts}: the worker of the last "
        "attempt was lost"
        if job.attempts > 1
        else ""
    )
    job.error = None
    job.worker = worker_name()
    session.commit()
    return job


def run_job(
    factory: sessionmaker[Session],
    job_id: int,
    function: JobFunction,
    settings: Settings,
    on_progress: Callable[[float], None] | None = None,
    task_id: str | None = None,
) -> str:
    """Run ``function`` as job ``job_id``: the whole worker-side lifecycle. Returns the
    final state (or "skipped"). ``on_progress`` hears each progress fraction written;
    ``task_id``: the delivered message's, when there is one."""
    with factory() as session:
        try:
            job = begin_job(session, job_id, settings, task_id)
        except Exception as exc:
            # Never leave a delivered job queued forever because starting it broke.
            session.rollback()
            log.error("job %s could not start:\n%s", job_id, traceback.format_exc())
            failed = session.get(Job, job_id)
            if failed is not None and failed.state not in FINISHED_STATES:
                finish_job(
                    session,
                    failed,
                    JobState.failed,
                    error=f"could not start: {describe_error(exc)}",
                )
            return "failed"
        if job is None:
            return "skipped"
        handle = JobHandle(
            job_id=job.id,
            attempt=job.attempts,
            factory=factory,
            settings=settings,
            on_progress=on_progress,
        )
        state, error, message, result = JobState.failed, None, None, None
        with _Heartbeat(handle, settings.job_heartbeat_s):
            try:
                # The kind's schema, whoever stored the inputs: a bad one fails here.
                get_job_kind(job.kind).parse(dict(job.inputs or {}), internal=True)
                result = function(session, job, handle)
                state = JobState.succeeded
            except (JobCancelled, TrainingCancelled):
                state, message = JobState.cancelled, "cancelled"
            except Exception as exc:
                state, error = JobState.failed, describe_error(exc)
                if getattr(exc, "retryable", True) is False:
                    # Running it again cannot help (e.g. missing weights): no Retry.
                    result = {"retryable": False}
                log.error("job %s failed:\n%s", job_id, traceback.format_exc())
        return _complete(
            session, job_id, handle, state, error=error, message=message, result=result
        )


def describe_error(exc: BaseException) -> str:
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
    finish_job(session, job, state, error=error, message=message, result=result)
    if state == JobState.succeeded and not job.message:
        job.message = "done"
        session.commit()
    return state.value


def run_task(
    factory: sessionmaker[Session],
    settings: Settings,
    spec: JobKindSpec,
    args: Sequence[Any],
    kwargs: Mapping[str, Any],
    task_id: str | None = None,
) -> str:
    """A worker task of kind ``spec``: its message checked against ``TaskPayload``, the
    job run, then what follows the kind. A message that does not fit fails the job it
    names with the reason (nothing waits for it forever); one naming no job is dropped."""
    values = dict(kwargs)
    if len(args) == 1 and not values:
        values = {"job_id": args[0]}  # messages sent positionally
    elif args:
        values["args"] = list(args)
    try:
        payload = TaskPayload.model_validate(values)
    except ValidationError as exc:
        problem = describe_invalid(exc, "message", "unexpected key; a task message holds a job_id")
        reason = f"its task message was malformed ({problem})"
        return _reject(factory, values.get("job_id"), spec, reason)
    with factory() as session:
        kind = session.scalar(select(Job.kind).where(Job.id == payload.job_id))
    if kind is not None and kind != spec.name:
        reason = f"the job is of kind {kind}, but its task message came to {spec.task_name}"
        return _reject(factory, payload.job_id, spec, reason)
    state = run_job(factory, payload.job_id, runner_of(spec), settings, task_id=task_id)
    follow = follow_up_of(spec)
    if follow is not None:
        follow(factory, payload.job_id, settings)
    return state


def _reject(factory: sessionmaker[Session], job_id: object, spec: JobKindSpec, reason: str) -> str:
    log.error("%s message rejected for job %r: %s", spec.task_name, job_id, reason)
    if not isinstance(job_id, int) or isinstance(job_id, bool) or not 0 <= job_id <= MAX_DB_ID:
        return "rejected"
    with factory() as session:
        job = session.get(Job, job_id, with_for_update=True)
        if job is not None and job.state not in FINISHED_STATES:
            finish_job(session, job, JobState.failed, error=f"not run: {reason}")
    return "rejected"
