"""Webhooks: registering hooks, recording deliveries, and sending one attempt.

A delivery is a signed POST of a small JSON body: ``X-Seagrass-Signature`` carries
``sha256=<hex HMAC-SHA256 of the body with the hook's secret>``. A failed attempt is
tried again after a doubling wait, up to ``SEAGRASS_WEBHOOK_MAX_ATTEMPTS``; a hook whose
deliveries fail every attempt ``SEAGRASS_WEBHOOK_PAUSE_AFTER_FAILURES`` times in a row
is paused until an admin resumes it. Redirects are answers, not followed: a hook must
name the address that receives the events.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import hmac
import json
import secrets
import time
from dataclasses import dataclass
from typing import Any

import httpx
from sqlalchemy import delete, select, update
from sqlalchemy.orm import Session

from app.config import Settings
from app.db import utcnow
from app.errors import ProblemError
from app.webhooks.models import (
    FINISHED_DELIVERY,
    DeliveryStatus,
    Webhook,
    WebhookDelivery,
    WebhookEvent,
)
from app.webhooks.schemas import WebhookCreate

SECRET_PREFIX = "whsec_"
SIGNATURE_HEADER = "X-Seagrass-Signature"
EVENT_HEADER = "X-Seagrass-Event"
DELIVERY_HEADER = "X-Seagrass-Delivery"
USER_AGENT = "seagrass-webhooks/1"
# The receiver's answer is read this far, for the log; the rest is never downloaded.
EXCERPT_BYTES = 500
ERROR_CHARS = 500


# ------------------------------------------------------------------ hooks


def new_secret() -> str:
    return SECRET_PREFIX + secrets.token_urlsafe(32)


def sign(secret: str, body: bytes) -> str:
    """The signature header's value for ``body``."""
    return "sha256=" + hmac.new(secret.encode(), body, hashlib.sha256).hexdigest()


def list_hooks(session: Session, project_id: int) -> list[Webhook]:
    query = select(Webhook).where(Webhook.project_id == project_id)
    return list(session.scalars(query.order_by(Webhook.id)))


def get_hook(session: Session, project_id: int, hook_id: int) -> Webhook:
    """The project's hook; 404 for an unknown id or another project's hook."""
    hook = session.get(Webhook, hook_id)
    if hook is None or hook.project_id != project_id:
        raise ProblemError(404, f"webhook {hook_id} not found in this project")
    return hook


def create_hook(
    session: Session, project_id: int, body: WebhookCreate, user_id: int | None, limit: int
) -> Webhook:
    existing = session.scalars(select(Webhook.id).where(Webhook.project_id == project_id)).all()
    if len(existing) >= limit:
        raise ProblemError(
            409,
            f"this project already has {len(existing)} webhooks, the most allowed "
            "(SEAGRASS_WEBHOOK_MAX_PER_PROJECT); delete one you no longer use first",
        )
    hook = Webhook(
        project_id=project_id,
        url=body.url,
        events=[e.value for e in body.events],
        secret=new_secret(),
        active=True,
        consecutive_failures=0,
        created_by=user_id,
    )
    session.add(hook)
    session.flush()
    return hook


def rotate_secret(session: Session, hook: Webhook) -> Webhook:
    hook.secret = new_secret()
    hook.updated_at = utcnow()
    session.flush()
    return hook


def resume_hook(session: Session, hook: Webhook) -> Webhook:
    hook.active = True
    hook.paused_reason = None
    hook.paused_at = None
    hook.consecutive_failures = 0
    hook.updated_at = utcnow()
    session.flush()
    return hook


def list_deliveries(session: Session, hook: Webhook, limit: int) -> list[WebhookDelivery]:
    """The hook's newest deliveries first."""
    return list(
        session.scalars(
            select(WebhookDelivery)
            .where(WebhookDelivery.webhook_id == hook.id)
            .order_by(WebhookDelivery.id.desc())
            .limit(limit)
        )
    )


# ------------------------------------------------------------------ recording events


def subscribed_hooks(session: Session, project_id: int, event: WebhookEvent) -> list[Webhook]:
    """The project's active hooks that asked for ``event``."""
    hooks = session.scalars(
        select(Webhook).where(Webhook.project_id == project_id, Webhook.active.is_(True))
    )
    return [hook for hook in hooks if event.value in hook.events]


def event_body(
    event: WebhookEvent,
    project_id: int,
    data: dict[str, Any],
    links: dict[str, str],
    occurred_at: dt.datetime | None = None,
) -> str:
    """The JSON text every hook of the event receives (the signature covers these bytes)."""
    payload = {
        "event": event.value,
        "project_id": project_id,
        "occurred_at": (occurred_at or utcnow()).isoformat(),
        "data": data,
        "links": links,
    }
    return json.dumps(payload, separators=(",", ":"), sort_keys=True, default=str)


def record_delivery(
    session: Session,
    hook: Webhook,
    event: WebhookEvent,
    body: str,
    kept: int,
    after_job_id: int | None = None,
) -> WebhookDelivery:
    """A queued delivery of ``body`` to ``hook``; the hook's log keeps its newest ``kept``."""
    delivery = WebhookDelivery(
        webhook_id=hook.id,
        event=event.value,
        body=body,
        after_job_id=after_job_id,
        status=DeliveryStatus.queued.value,
        attempts=0,
    )
    session.add(delivery)
    session.flush()
    older = select(WebhookDelivery.id).where(WebhookDelivery.webhook_id == hook.id)
    stale = list(session.scalars(older.order_by(WebhookDelivery.id.desc()).offset(kept)))
    if stale:
        session.execute(delete(WebhookDelivery).where(WebhookDelivery.id.in_(stale)))
    return delivery


# ------------------------------------------------------------------ sending


@dataclass(frozen=True)
class Answer:
    """What one POST came to: ``ok`` for a 2xx; else ``error`` says why not."""

    ok: bool
    status: int | None
    excerpt: str
    error: str
    duration_ms: int


def post(url: str, body: bytes, headers: dict[str, str], timeout_s: float) -> Answer:
    """POST ``body`` once; never raises, never follows a redirect, reads little back."""
    started = time.monotonic()

    def answer(ok: bool, status: int | None, excerpt: str, error: str) -> Answer:
        duration = round((time.monotonic() - started) * 1000)
        return Answer(ok, status, excerpt, error[:ERROR_CHARS], duration)

    try:
        with (
            httpx.Client(timeout=timeout_s, follow_redirects=False) as client,
            client.stream("POST", url, content=body, headers=headers) as response,
        ):
            excerpt = _read_excerpt(response, started + timeout_s)
    except httpx.TimeoutException:
        return answer(False, None, "", f"no answer within {timeout_s:g} s")
    except httpx.ConnectError as exc:
        return answer(False, None, "", f"could not connect: {exc or type(exc).__name__}")
    except (httpx.HTTPError, httpx.InvalidURL, ValueError, OSError) as exc:
        return answer(False, None, "", f"the request failed: {exc or type(exc).__name__}")
    status = response.status_code
    if response.is_redirect:
        where = response.headers.get("location", "")[:200]
        return answer(
            False,
            status,
            excerpt,
            f"answered {status}, a redirect to {where or 'another address'}; redirects are "
            "not followed, so register the address the events should reach",
        )
    if not 200 <= status < 300:
        return answer(False, status, excerpt, f"answered HTTP {status}")
    return answer(True, status, excerpt, "")


def _read_excerpt(response: httpx.Response, deadline: float) -> str:
    """The first EXCERPT_BYTES of the answer, read until the attempt's deadline."""
    read = b""
    for chunk in response.iter_raw(EXCERPT_BYTES):
        read += chunk
        if len(read) >= EXCERPT_BYTES or time.monotonic() > deadline:
            break
    return read[:EXCERPT_BYTES].decode("utf-8", "replace")


def headers_for(hook: Webhook, delivery: WebhookDelivery, body: bytes) -> dict[str, str]:
    return {
        "Content-Type": "application/json",
        "User-Agent": USER_AGENT,
        # The excerpt is read raw: a compressed answer would be unreadable there.
        "Accept-Encoding": "identity",
        EVENT_HEADER: delivery.event,
        DELIVERY_HEADER: str(delivery.id),
        SIGNATURE_HEADER: sign(hook.secret, body),
    }


def backoff_s(attempts: int, settings: Settings) -> float:
    """The wait after the ``attempts``-th failed attempt: doubling, capped."""
    return float(
        min(settings.webhook_retry_base_s * 2 ** max(0, attempts - 1), settings.webhook_retry_max_s)
    )


def pending(session: Session, delivery_id: int) -> tuple[WebhookDelivery, Webhook] | None:
    """The delivery and its hook while it still has attempts to make."""
    delivery = session.get(WebhookDelivery, delivery_id)
    if delivery is None or delivery.status in FINISHED_DELIVERY:
        return None
    hook = session.get(Webhook, delivery.webhook_id)
    return (delivery, hook) if hook is not None else None


def skip(session: Session, delivery: WebhookDelivery, reason: str) -> None:
    delivery.status = DeliveryStatus.skipped.value
    delivery.error = reason[:ERROR_CHARS]
    delivery.next_attempt_at = None
    delivery.finished_at = utcnow()
    session.commit()


def attempt(
    session: Session, delivery: WebhookDelivery, hook: Webhook, settings: Settings
) -> float | None:
    """Make one attempt at ``delivery``; the seconds until the next one, or None when
    the delivery is finished (sent, failed for good, or skipped)."""
    if not hook.active:
        skip(session, delivery, "not sent: the webhook is paused")
        return None
    url, body = hook.url, delivery.body.encode()
    headers = headers_for(hook, delivery, body)
    delivery.attempts += 1
    delivery.last_attempt_at = utcnow()
    # Counted before the POST, and no transaction is held while the receiver answers.
    session.commit()
    answer = post(url, body, headers, settings.webhook_timeout_s)
    delivery.response_status = answer.status
    delivery.response_excerpt = answer.excerpt
    delivery.error = answer.error
    delivery.duration_ms = answer.duration_ms
    if answer.ok:
        delivery.status = DeliveryStatus.succeeded.value
        delivery.next_attempt_at, delivery.finished_at = None, utcnow()
        session.execute(update(Webhook).where(Webhook.id == hook.id).values(consecutive_failures=0))
        session.commit()
        return None
    if delivery.attempts < settings.webhook_max_attempts:
        wait = backoff_s(delivery.attempts, settings)
        delivery.status = DeliveryStatus.retrying.value
        delivery.next_attempt_at = utcnow() + dt.timedelta(seconds=wait)
        session.commit()
        return wait
    delivery.status = DeliveryStatus.failed.value
    delivery.next_attempt_at, delivery.finished_at = None, utcnow()
    _count_failure(session, hook, settings, answer.error)
    session.commit()
    return None


def _count_failure(session: Session, hook: Webhook, settings: Settings, error: str) -> None:
    """One more delivery failed for good; pause the hook when too many did in a row."""
    session.execute(
        update(Webhook)
        .where(Webhook.id == hook.id)
        .values(consecutive_failures=Webhook.consecutive_failures + 1)
    )
    session.refresh(hook)
    limit = settings.webhook_pause_after_failures
    if hook.active and hook.consecutive_failures >= limit:
        hook.active = False
        hook.paused_at = utcnow()
        hook.paused_reason = (
            f"{_count(hook.consecutive_failures, 'delivery', 'deliveries')} in a row failed "
            f"({_count(settings.webhook_max_attempts, 'attempt', 'attempts')} each); "
            f"the last one: {error}."
        )[:500]


def _count(n: int, one: str, many: str) -> str:
    return f"{n} {one if n == 1 else many}"
