"""Webhook deliveries: one task per delivery, which makes one attempt and, while the
delivery has attempts left (or waits for the job that raised it), runs again later.

The waits are Celery retries with a countdown, so no worker sits idle through a
backoff; the attempt count lives on the delivery row (``app.webhooks.service``)."""

from __future__ import annotations

import logging
from typing import Any

from app.flows.notify import DELIVER_TASK, deliver
from worker.celery_app import app, session_factory, settings

log = logging.getLogger(__name__)


@app.task(name=DELIVER_TASK, bind=True)
def deliver_webhook(self: Any, delivery_id: int) -> str:
    try:
        wait = deliver(session_factory(), int(delivery_id), settings)
    except Exception as exc:
        # The database was away, say: try again later rather than leave it queued.
        log.warning("webhook delivery %s broke; trying again later", delivery_id, exc_info=True)
        raise self.retry(
            exc=exc,
            countdown=settings.webhook_retry_base_s,
            max_retries=settings.webhook_max_attempts,
        ) from exc
    if wait is not None:
        # Unbounded here: the delivery's own attempt limit (or its job's end) stops it.
        raise self.retry(countdown=wait, max_retries=None)
    return "done"
