"""The retraining policy's trigger after label writes.

In auto mode it enqueues the trainings whose thresholds have passed, through the job
service (whose exclusive key keeps one training per project and kind). Label routes and
imports call ``on_labels_changed`` after they commit.
"""

from __future__ import annotations

import logging

from sqlalchemy.orm import Session

from app.config import Settings
from app.db import utcnow
from app.jobs import service as jobs
from app.projects.models import Project
from app.queue import QueueClient, QueueUnavailable, get_queue_client
from app.retraining.models import RetrainingMode, RetrainingPolicy
from app.retraining.service import TRAIN_KINDS, check_train_params, get_policy, next_training

log = logging.getLogger(__name__)


def default_queue(settings: Settings) -> QueueClient:
    return get_queue_client(settings)


def evaluate_trigger(
    session: Session,
    project: Project,
    settings: Settings,
    queue: QueueClient | None = None,
    user_id: int | None = None,
) -> dict[str, int]:
    """Enqueue the trainings that are due; returns {kind: job id} of those started."""
    policy = get_policy(session, project.id)
    if policy.mode != RetrainingMode.auto.value or policy.frozen:
        return {}
    plan = next_training(session, project, policy)
    started: dict[str, int] = {}
    reasons: list[str] = []
    for status in plan.kinds:
        if not status.due:
            continue
        inputs = check_train_params({status.kind: dict(policy.train_params.get(status.kind, {}))})
        try:
            job = jobs.submit_job(
                session,
                queue or default_queue(settings),
                project_id=project.id,
                kind=TRAIN_KINDS[status.kind],
                inputs=inputs[status.kind],
                user_id=user_id,
            )
        except jobs.JobConflict:  # another request started it a moment ago
            continue
        except QueueUnavailable:
            log.warning("automatic %s training for project %s not queued", status.kind, project.id)
            continue
        started[status.kind] = job.id
        reasons.append(f"{status.kind}: {status.reason}")
    if started:
        stored = session.get(RetrainingPolicy, project.id)
        if stored is not None:
            stored.last_trigger = {
                "at": utcnow().isoformat(),
                "jobs": started,
                "reason": "; ".join(reasons),
            }
            session.commit()
    return started


def on_labels_changed(
    session: Session,
    project: Project,
    settings: Settings,
    user_id: int | None = None,
    queue: QueueClient | None = None,
) -> dict[str, int]:
    """Hook after a committed label or cell change; returns {kind: job id} of the
    trainings it started, so the save can say so. Never fails the label write."""
    try:
        return evaluate_trigger(session, project, settings, queue, user_id=user_id)
    except Exception:
        session.rollback()
        log.exception("retraining trigger for project %s failed", project.id)
        return {}
