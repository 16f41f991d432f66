"""Telling a project's webhooks what happened: the events the flows raise, with links
to what they are about, and the worker's delivery of each one.

Raising an event records one queued delivery per subscribed hook and enqueues its task
(``seagrass.deliver_webhook``); it never raises and never waits for a receiver, so
what raised it (a training, a promotion by hand) cannot fail or slow down because of a
webhook. An event a job raises before it has finished (images predicted, export ready)
is sent once that job has succeeded, so its links work when the receiver follows them.
"""

from __future__ import annotations

import datetime as dt
import logging
import uuid
from collections.abc import Sequence
from typing import Any

from sqlalchemy.orm import Session, sessionmaker

from app import queue as queues
from app.config import Settings
from app.db import utcnow
from app.errors import ProblemError
from app.jobs.models import FINISHED_STATES, Job, JobState
from app.modelversions.models import ModelVersion
from app.queue import QueueClient, QueueUnavailable
from app.webhooks import service as webhooks
from app.webhooks.models import Webhook, WebhookDelivery, WebhookEvent

log = logging.getLogger(__name__)

DELIVER_TASK = "seagrass.deliver_webhook"


def links(
    project_id: int,
    settings: Settings,
    *,
    job_id: int | None = None,
    version_id: int | None = None,
) -> dict[str, str]:
    """Addresses under the public URL (SEAGRASS_PUBLIC_URL) of what an event is about."""
    base = settings.base_url()
    api = f"{base}/api/v1/projects/{project_id}"
    found = {"project": f"{base}/#/p/{project_id}/gallery"}
    if job_id is not None:
        found["job"] = f"{api}/jobs/{job_id}"
    if version_id is not None:
        found["model_version"] = f"{api}/models/{version_id}"
        found["models"] = f"{base}/#/p/{project_id}/models"
    return found


def notify(
    session: Session,
    project_id: int,
    event: WebhookEvent,
    data: dict[str, Any],
    found_links: dict[str, str],
    settings: Settings,
    *,
    after_job_id: int | None = None,
    queue: QueueClient | None = None,
) -> list[int]:
    """Queue ``event`` for every active hook of the project that asked for it; returns
    the delivery ids. Commits the session (the caller's work is committed already)."""
    try:
        hooks = webhooks.subscribed_hooks(session, project_id, event)
        if not hooks:
            return []
        body = webhooks.event_body(event, project_id, data, found_links)
        kept = settings.webhook_deliveries_kept
        deliveries = [
            webhooks.record_delivery(session, hook, event, body, kept, after_job_id)
            for hook in hooks
        ]
        session.commit()
    except Exception:
        session.rollback()
        log.exception("webhook event %s of project %s was not recorded", event, project_id)
        return []
    _enqueue(session, settings, queue, deliveries)
    return [d.id for d in deliveries]


def send_test(
    session: Session, hook: Webhook, settings: Settings, queue: QueueClient | None = None
) -> WebhookDelivery:
    """Queue a ``ping`` to ``hook`` alone (409 when it is paused, 503 without a broker)."""
    if not hook.active:
        raise ProblemError(409, "this webhook is paused; resume it before sending a test")
    body = webhooks.event_body(
        WebhookEvent.ping,
        hook.project_id,
        {"webhook_id": hook.id, "message": "a test delivery from Seagrass"},
        links(hook.project_id, settings),
    )
    kept = settings.webhook_deliveries_kept
    delivery = webhooks.record_delivery(session, hook, WebhookEvent.ping, body, kept)
    session.commit()
    _enqueue(session, settings, queue, [delivery])
    if delivery.status == "skipped":
        raise QueueUnavailable(delivery.error)  # 503 with Retry-After (app.errors)
    return delivery


def _enqueue(
    session: Session,
    settings: Settings,
    queue: QueueClient | None,
    deliveries: Sequence[WebhookDelivery],
) -> None:
    client = queue or queues.get_queue_client(settings)
    down: QueueUnavailable | None = None
    for delivery in deliveries:
        if down is None:
            try:
                client.send(DELIVER_TASK, {"delivery_id": delivery.id}, str(uuid.uuid4()))
                continue
            except QueueUnavailable as exc:
                down = exc
        # One wait for a dead broker is enough: the request that raised it goes on.
        log.warning("webhook delivery %s not queued: %s", delivery.id, down.detail)
        webhooks.skip(session, delivery, f"not queued: {down.detail}")


# ------------------------------------------------------------------ the events


def images_predicted(
    session: Session, job: Job, result: dict[str, Any], settings: Settings
) -> list[int]:
    data = {
        "job_id": job.id,
        "model_version_id": result.get("model_version_id"),
        "predicted": result.get("predicted", 0),
        "skipped_existing": result.get("skipped_existing", 0),
        "cannot_map": result.get("cannot_map", 0),
        "failed": len(result.get("failed", [])),
    }
    found = links(job.project_id, settings, job_id=job.id)
    return notify(
        session,
        job.project_id,
        WebhookEvent.images_predicted,
        data,
        found,
        settings,
        after_job_id=job.id,
    )


def export_ready(
    session: Session, job: Job, result: dict[str, Any], settings: Settings
) -> list[int]:
    data = {
        "job_id": job.id,
        "format": result.get("format"),
        "filename": result.get("filename"),
        "size": result.get("size"),
    }
    found = links(job.project_id, settings, job_id=job.id)
    found["file"] = f"{found['job']}/file"
    return notify(
        session,
        job.project_id,
        WebhookEvent.export_ready,
        data,
        found,
        settings,
        after_job_id=job.id,
    )


def model_promoted(
    session: Session,
    version: ModelVersion,
    how: str,
    user_id: int | None,
    settings: Settings,
    queue: QueueClient | None = None,
) -> list[int]:
    """``how``: "by hand", "automatically" (after a training) or "rollback"."""
    data = {
        "model_version_id": version.id,
        "kind": version.kind,
        "how": how,
        "user_id": user_id,
    }
    found = links(version.project_id, settings, version_id=version.id)
    return notify(
        session, version.project_id, WebhookEvent.model_promoted, data, found, settings, queue=queue
    )


def training_finished(
    factory: sessionmaker[Session],
    job_id: int,
    evaluation: dict[str, Any] | None,
    settings: Settings,
    queue: QueueClient | None = None,
) -> list[int]:
    """A training job ended: its outcome, and the promotion when it won one. Never raises."""
    try:
        with factory() as session:
            job = session.get(Job, job_id)
            if job is None or job.state not in FINISHED_STATES:
                return []
            result = job.result or {}
            version_id = result.get("model_version_id")
            data = {
                "job_id": job.id,
                "kind": job.kind,
                "state": job.state,
                "error": job.error,
                "model_version_id": version_id,
                "decision": (evaluation or {}).get("decision"),
                "reason": (evaluation or {}).get("reason"),
                "what_next": (evaluation or {}).get("what_next"),
            }
            found = links(job.project_id, settings, job_id=job.id, version_id=version_id)
            ids = notify(
                session,
                job.project_id,
                WebhookEvent.training_finished,
                data,
                found,
                settings,
                queue=queue,
            )
            version = session.get(ModelVersion, version_id) if version_id else None
            if version is not None and data["decision"] == "promoted":
                ids += model_promoted(session, version, "automatically", None, settings, queue)
            return ids
    except Exception:
        log.exception("the webhooks of training job %s were not told", job_id)
        return []


# ------------------------------------------------------------------ the worker's side


def deliver(factory: sessionmaker[Session], delivery_id: int, settings: Settings) -> float | None:
    """One attempt at a delivery; the seconds until the task should run again, or None
    when it is finished."""
    with factory() as session:
        found = webhooks.pending(session, delivery_id)
        if found is None:
            return None  # sent, given up, or its hook was deleted
        delivery, hook = found
        if delivery.after_job_id is not None:
            job = session.get(Job, delivery.after_job_id)
            state = job.state if job is not None else "deleted"
            if state not in FINISHED_STATES and state != "deleted":
                waited = utcnow() - delivery.created_at
                if waited < dt.timedelta(seconds=settings.task_time_limit_s):
                    return settings.webhook_job_poll_s
            if state != JobState.succeeded.value:
                webhooks.skip(
                    session,
                    delivery,
                    f"not sent: job #{delivery.after_job_id}, which raised it, was {state}",
                )
                return None
        return webhooks.attempt(session, delivery, hook, settings)
