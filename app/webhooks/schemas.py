"""Webhook requests and answers. The secret appears only in ``WebhookCreated`` (the answer
to creating a hook or rotating its secret); lists and reads never carry it."""

from __future__ import annotations

import datetime as dt
import string
from typing import Literal
from urllib.parse import urlsplit

from pydantic import BaseModel, ConfigDict, Field, field_validator

from app.webhooks.models import Webhook, WebhookEvent

URL_MAX_LENGTH = 2000
# Printable ASCII without the space: a URL with a space, a control character or
# non-ASCII text would not be sent as typed, and the admin must see what is used.
_URL_CHARACTERS = frozenset(string.printable) - frozenset(string.whitespace)


def check_url(url: str) -> str:
    """The URL as given, when it is an absolute http(s) URL with a host; else ValueError
    with what to change."""
    if not url:
        raise ValueError("give the URL to send events to, e.g. https://example.org/hooks/seagrass")
    if any(c not in _URL_CHARACTERS for c in url):
        raise ValueError(
            "the URL has a space, a line break or a non-ASCII character; "
            "percent-encode it (e.g. %20 for a space)"
        )
    try:
        parts = urlsplit(url)
        port = parts.port
    except ValueError as exc:
        raise ValueError(f"not a valid URL ({exc})") from None
    if parts.scheme.lower() not in ("http", "https"):
        raise ValueError("only http:// and https:// URLs can receive webhooks")
    if not parts.hostname:
        raise ValueError("the URL needs a host name, as in https://example.org/hooks")
    if port == 0:
        raise ValueError("the URL's port must be between 1 and 65535")
    return url


class WebhookCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    url: str = Field(max_length=URL_MAX_LENGTH)
    # Repeats are dropped, so the bound is generous and only stops a huge list early.
    events: list[WebhookEvent] = Field(min_length=1, max_length=20)

    @field_validator("url")
    @classmethod
    def _url(cls, value: str) -> str:
        return check_url(value)

    @field_validator("events")
    @classmethod
    def _subscribable(cls, value: list[WebhookEvent]) -> list[WebhookEvent]:
        if WebhookEvent.ping in value:
            raise ValueError("ping is sent only by “Send a test delivery”; choose other events")
        return list(dict.fromkeys(value))


class WebhookRead(BaseModel):
    id: int
    project_id: int
    url: str
    events: list[str]
    state: Literal["active", "paused"]
    paused_reason: str | None
    paused_at: dt.datetime | None
    consecutive_failures: int
    created_at: dt.datetime

    @classmethod
    def of(cls, hook: Webhook) -> WebhookRead:
        return cls(
            id=hook.id,
            project_id=hook.project_id,
            url=hook.url,
            events=list(hook.events),
            state="active" if hook.active else "paused",
            paused_reason=hook.paused_reason,
            paused_at=hook.paused_at,
            consecutive_failures=hook.consecutive_failures,
            created_at=hook.created_at,
        )


class WebhookCreated(WebhookRead):
    """The hook with its signing secret: shown this once and never again."""

    secret: str
    signature_header: str


class DeliveryRead(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: int
    webhook_id: int
    event: WebhookEvent
    status: str
    attempts: int
    response_status: int | None
    response_excerpt: str
    error: str
    duration_ms: int | None
    created_at: dt.datetime
    last_attempt_at: dt.datetime | None
    next_attempt_at: dt.datetime | None
    finished_at: dt.datetime | None
