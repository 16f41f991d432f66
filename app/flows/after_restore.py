"""Jobs after ``seagrass restore``: a snapshot may hold jobs that were queued or running
when the backup was taken. Their task messages and workers belong to the old
installation, so without this they would wait forever.

- Running jobs fail with the reason: their worker's half-done work is not in the
  snapshot, so a person starts them again (Retry).
- Queued jobs are sent to this installation's queue again and run when a worker
  starts; one with a cancel request is cancelled; when the queue cannot be reached
  they fail with the reason instead of waiting.
"""

from __future__ import annotations

import uuid
from dataclasses import dataclass, field

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.jobs.kinds import JOB_KINDS, TaskPayload
from app.jobs.models import Job, JobState
from app.jobs.service import finish_job
from app.queue import QueueClient, QueueUnavailable

INTERRUPTED = (
    "interrupted by the restore: it was running when the backup was taken, and its "
    "unfinished work is not in the backup; start it again"
)


@dataclass
class SettledJobs:
    requeued: list[int] = field(default_factory=list)
    failed: list[int] = field(default_factory=list)
    cancelled: list[int] = field(default_factory=list)

    def describe(self) -> str:
        parts = [
            f"{len(ids)} {what}"
            for ids, what in (
                (self.requeued, "queued jobs sent to the queue again"),
                (self.failed, "jobs failed (start them again)"),
                (self.cancelled, "jobs cancelled as asked"),
            )
            if ids
        ]
        return "Jobs from the backup: " + "; ".join(parts) + "." if parts else ""


def settle_jobs_after_restore(session: Session, queue: QueueClient) -> SettledJobs:
    """Fail the snapshot's running jobs and queue its queued ones again (see above)."""
    settled = SettledJobs()
    for job in session.scalars(
        select(Job).where(Job.state == JobState.running.value).order_by(Job.id)
    ):
        finish_job(session, job, JobState.failed, error=INTERRUPTED)
        settled.failed.append(job.id)
    queued = list(
        session.scalars(select(Job).where(Job.state == JobState.queued.value).order_by(Job.id))
    )
    down: str | None = None
    for job in queued:
        if job.cancel_requested:
            finish_job(session, job, JobState.cancelled, message="cancelled before it started")
            settled.cancelled.append(job.id)
            continue
        spec = JOB_KINDS.get(job.kind)
        if spec is None:
            finish_job(session, job, JobState.failed, error=f"{job.kind} jobs no longer exist")
            settled.failed.append(job.id)
            continue
        if down is None:
            # A new task id: a message of the old installation's, should its broker
            # still hold one, is dropped by the worker.
            job.celery_task_id = str(uuid.uuid4())
            job.message = "queued again after the restore; waiting for a worker"
            session.commit()
            try:
                queue.send(
                    spec.task_name, TaskPayload(job_id=job.id).model_dump(), job.celery_task_id
                )
                settled.requeued.append(job.id)
                continue
            except QueueUnavailable as exc:
                down = exc.detail
        reason = (
            "queued when the backup was taken, but the job queue could not be reached "
            f"during the restore ({down}); start it again"
        )
        finish_job(session, job, JobState.failed, error=reason)
        settled.failed.append(job.id)
    return settled
