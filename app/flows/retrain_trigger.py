"""The retraining policy's trigger after label writes.

In auto mode it enqueues the training whose threshold has passed, through the job
service (whose exclusive key keeps one training per project and kind; the policy's
``next_training`` keeps one per project). Label routes and imports call
``on_labels_changed`` after they commit; ``retrain_now`` is the by-hand start.
"""

from __future__ import annotations

import logging
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.config import Settings
from app.db import utcnow
from app.jobs import service as jobs
from app.jobs.models import Job
from app.modelversions import service as registry
from app.projects.models import Project
from app.queue import QueueClient, QueueUnavailable, get_queue_client
from app.retraining.models import RetrainingMode, RetrainingPolicy
from app.retraining.service import (
    FINETUNE_PARAMS,
    TRAIN_KINDS,
    active_training,
    check_train_params,
    get_policy,
    last_training,
    next_training,
    train_inputs,
)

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
    """Enqueue the first training that is due; returns {kind: job id} of the one started.

    One at a time per project: while a training runs nothing is due, and reviews saved
    meanwhile count for the next one, which ``after_training`` starts when it succeeds.
    A burst of saves thus makes one training, however many cross the threshold."""
    policy = get_policy(session, project.id)
    if policy.mode != RetrainingMode.auto.value or policy.frozen:
        return {}
    _hold_project(session, project)
    plan = next_training(session, project, policy)
    for status in plan.kinds:
        if not status.due:
            continue
        try:
            job = _submit(session, project, settings, queue, user_id, policy, status.kind)
        except jobs.JobConflict:  # another request started it a moment ago
            session.rollback()
            return {}
        except QueueUnavailable:
            log.warning("automatic %s training for project %s not queued", status.kind, project.id)
            return {}
        stored = session.get(RetrainingPolicy, project.id)
        if stored is not None:
            stored.last_trigger = {
                "at": utcnow().isoformat(),
                "jobs": {status.kind: job.id},
                "reason": f"{status.kind}: {status.reason}",
            }
            session.commit()
        return {status.kind: job.id}
    session.commit()  # nothing due: let the next save look
    return {}


def _hold_project(session: Session, project: Project) -> None:
    """Lock the project's row until this transaction ends (PostgreSQL; SQLite writes one
    at a time anyway): two saves at once cannot both see no training running and start
    one each, of two kinds that the job service's per-kind key would both let through."""
    # FOR NO KEY UPDATE: rows that only refer to the project (label events) still go in.
    held = select(Project.id).where(Project.id == project.id).with_for_update(key_share=True)
    session.execute(held)


def retrain_now(
    session: Session,
    project: Project,
    settings: Settings,
    queue: QueueClient | None,
    user_id: int | None,
) -> Job:
    """Start a retraining by hand, whatever the thresholds: the first of the policy's
    kinds that has been trained before (Train makes the first model). Raises JobConflict
    while a training runs, and RetrainRefused when no kind has been trained yet."""
    policy = get_policy(session, project.id)
    _hold_project(session, project)
    running = active_training(session, project.id)
    if running is not None:
        session.commit()
        raise jobs.JobConflict(
            f"training job #{running.id} is {running.state}; your reviews count for the "
            "next one, which can start when it ends",
            running,
        )
    for kind in policy.kinds:
        if last_training(session, project.id, kind) is not None:
            return _submit(session, project, settings, queue, user_id, policy, kind)
    session.commit()
    raise RetrainRefused("no model to retrain yet: press Train to make the first one")


class RetrainRefused(Exception):
    """Nothing to retrain (the API answers 409)."""


def _submit(
    session: Session,
    project: Project,
    settings: Settings,
    queue: QueueClient | None,
    user_id: int | None,
    policy: RetrainingPolicy,
    kind: str,
) -> Job:
    """A training of ``kind`` with the policy's parameters (JobConflict, QueueUnavailable)."""
    return jobs.submit_job(
        session,
        queue or default_queue(settings),
        project_id=project.id,
        kind=TRAIN_KINDS[kind],
        inputs=retrain_inputs(session, project.id, policy, kind),
        user_id=user_id,
    )


def retrain_inputs(
    session: Session, project_id: int, policy: RetrainingPolicy, kind: str
) -> dict[str, Any]:
    """A retraining's job inputs: the policy's train_params, over the short fine-tune
    schedule when the training continues from the serving model (init "active" and an
    active version of that backbone); otherwise over the job's own defaults."""
    given = check_train_params({kind: dict(policy.train_params.get(kind, {}))})[kind]
    inputs = train_inputs(kind, given)
    current = registry.active_version_of_kind(session, project_id, kind)
    continues = (
        inputs.get("init") == "active"
        and current is not None
        and current.file_key is not None
        and registry.version_backbone(current) == inputs.get("backbone")
    )
    if continues:
        inputs = train_inputs(kind, {**FINETUNE_PARAMS.get(kind, {}), **given})
    return inputs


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
