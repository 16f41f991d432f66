"""Job records: submit, cancel, retry, list and find jobs, and finish one.

The database row is the only source of truth for a job's state. The worker side is
``app.jobs.runner``, the reaper of lost workers ``app.jobs.reaper``, and what each kind
is (its parameters, task, queue, exclusivity) ``app.jobs.kinds``.
"""

from __future__ import annotations

import datetime as dt
import uuid
from collections.abc import Sequence
from typing import Any

from sqlalchemy import func, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.db import utcnow
from app.jobs.kinds import JOB_KINDS, TaskPayload, get_job_kind
from app.jobs.models import FINISHED_STATES, Job, JobState, inputs_key
from app.queue import QueueClient, QueueUnavailable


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


def exclusive_key(project_id: int, kind: str) -> str | None:
    return get_job_kind(kind).exclusive_key(project_id)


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
    payload = TaskPayload(job_id=job.id).model_dump()
    try:
        queue.send(JOB_KINDS[kind].task_name, payload, str(job.celery_task_id))
    except QueueUnavailable as exc:
        finish_job(session, job, JobState.failed, error=f"not queued: {exc.detail}")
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
    if kind not in JOB_KINDS:
        raise JobError(f"unknown job kind {kind!r}; expected one of {', '.join(JOB_KINDS)}")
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
    """Queued jobs are cancelled at once; running ones stop at their next batch.

    The flag goes in first and the state is read again after it: a worker starting the
    job at this moment either sees the flag and does not run it, or already runs it and
    stops at its next check (writing "cancelled" over a start would leave it running)."""
    if job.state in FINISHED_STATES:
        raise JobStateError(f"job {job.id} is already {job.state}")
    session.execute(
        update(Job)
        .where(Job.id == job.id, Job.state.not_in([s.value for s in FINISHED_STATES]))
        .values(cancel_requested=True, message="cancelling", updated_at=utcnow())
    )
    session.commit()
    session.refresh(job)
    if job.state == JobState.queued.value:
        finish_job(session, job, JobState.cancelled, message="cancelled before it started")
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
    finish_job(session, job, JobState.failed, error=reason)


def finish_job(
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
