"""Webhooks: URLs a project admin registers for events, and each hook's delivery log."""

from __future__ import annotations

import datetime as dt
import enum

from sqlalchemy import JSON, Boolean, ForeignKey, Index, Integer, String, Text
from sqlalchemy.orm import Mapped, mapped_column

from app.db import Base, UTCDateTime, utcnow


class WebhookEvent(enum.StrEnum):
    images_predicted = "images.predicted"
    training_finished = "training.finished"
    model_promoted = "model.promoted"
    export_ready = "export.ready"
    # Sent only by "Send a test delivery": checks the receiver and the signature.
    ping = "ping"


SUBSCRIBABLE_EVENTS = tuple(e for e in WebhookEvent if e is not WebhookEvent.ping)


class DeliveryStatus(enum.StrEnum):
    queued = "queued"
    # Failed at least once; another attempt is due at ``next_attempt_at``.
    retrying = "retrying"
    succeeded = "succeeded"
    failed = "failed"
    # Not sent: the hook was paused, or the job the event is about did not succeed.
    skipped = "skipped"


FINISHED_DELIVERY = frozenset(
    {DeliveryStatus.succeeded, DeliveryStatus.failed, DeliveryStatus.skipped}
)


class Webhook(Base):
    __tablename__ = "webhooks"
    __table_args__ = {"sqlite_autoincrement": True}

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    project_id: Mapped[int] = mapped_column(
        ForeignKey("projects.id", ondelete="CASCADE"), index=True
    )
    # Exactly as the admin typed it (checked, never rewritten).
    url: Mapped[str] = mapped_column(String(2000))
    events: Mapped[list[str]] = mapped_column(JSON, default=list)
    # Signs each delivery; the worker needs it, so it is stored, and shown only once.
    secret: Mapped[str] = mapped_column(String(100))
    active: Mapped[bool] = mapped_column(Boolean, default=True)
    paused_reason: Mapped[str | None] = mapped_column(String(500), nullable=True)
    paused_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime(), nullable=True)
    # Deliveries that failed every attempt since the last success (or resume).
    consecutive_failures: Mapped[int] = mapped_column(Integer, default=0)
    created_by: Mapped[int | None] = mapped_column(
        ForeignKey("users.id", ondelete="SET NULL"), nullable=True
    )
    created_at: Mapped[dt.datetime] = mapped_column(UTCDateTime(), default=utcnow)
    updated_at: Mapped[dt.datetime] = mapped_column(UTCDateTime(), default=utcnow)


class WebhookDelivery(Base):
    __tablename__ = "webhook_deliveries"
    __table_args__ = (
        Index("ix_webhook_deliveries_webhook_id_id", "webhook_id", "id"),
        {"sqlite_autoincrement": True},
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    webhook_id: Mapped[int] = mapped_column(ForeignKey("webhooks.id", ondelete="CASCADE"))
    event: Mapped[str] = mapped_column(String(40))
    # The exact bytes sent (UTF-8 JSON), so every attempt carries the same signature.
    body: Mapped[str] = mapped_column(Text)
    # Raised by a job before it finished: sent once that job has succeeded, skipped
    # when it did not (a download link must work when the receiver follows it).
    after_job_id: Mapped[int | None] = mapped_column(Integer, nullable=True)
    status: Mapped[str] = mapped_column(String(16), default=DeliveryStatus.queued.value)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    response_status: Mapped[int | None] = mapped_column(Integer, nullable=True)
    response_excerpt: Mapped[str] = mapped_column(String(500), default="")
    error: Mapped[str] = mapped_column(String(500), default="")
    duration_ms: Mapped[int | None] = mapped_column(Integer, nullable=True)
    created_at: Mapped[dt.datetime] = mapped_column(UTCDateTime(), default=utcnow)
    last_attempt_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime(), nullable=True)
    next_attempt_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime(), nullable=True)
    finished_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime(), nullable=True)
