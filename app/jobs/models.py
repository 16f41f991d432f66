"""Job records: one row per background job, the only source of truth for its state."""

from __future__ import annotations

import datetime as dt
import enum
import hashlib
import json
from typing import Any

from sqlalchemy import JSON, Boolean, Float, ForeignKey, Index, Integer, String, Text
from sqlalchemy.orm import Mapped, mapped_column

from app.db import Base, UTCDateTime, utcnow
from app.jobs.kinds import JobKind

# The kinds' names, for code that names one kind (their specs: app.jobs.kinds).
__all__ = ["FINISHED_STATES", "Job", "JobKind", "JobState", "inputs_key"]


class JobState(enum.StrEnum):
    queued = "queued"
    running = "running"
    succeeded = "succeeded"
    failed = "failed"
    cancelled = "cancelled"


FINISHED_STATES = frozenset({JobState.succeeded, JobState.failed, JobState.cancelled})


def inputs_key(inputs: dict[str, Any]) -> str:
    """The digest of a job's inputs stored in ``Job.inputs_key`` (canonical JSON)."""
    text = json.dumps(inputs, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()


class Job(Base):
    __tablename__ = "jobs"
    __table_args__ = (
        Index("ix_jobs_project_id_state", "project_id", "state"),
        Index("ix_jobs_project_id_updated_at", "project_id", "updated_at"),
        Index("ix_jobs_state_heartbeat_at", "state", "heartbeat_at"),
        Index("ix_jobs_project_id_kind_inputs_key", "project_id", "kind", "inputs_key"),
        {"sqlite_autoincrement": True},
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    project_id: Mapped[int] = mapped_column(ForeignKey("projects.id", ondelete="CASCADE"))
    kind: Mapped[str] = mapped_column(String(32))
    state: Mapped[str] = mapped_column(String(16), default=JobState.queued.value)
    progress: Mapped[float] = mapped_column(Float, default=0.0)
    stage: Mapped[str] = mapped_column(String(64), default="")
    message: Mapped[str] = mapped_column(String(2000), default="")
    eta_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime(), nullable=True)
    created_at: Mapped[dt.datetime] = mapped_column(UTCDateTime(), default=utcnow)
    updated_at: Mapped[dt.datetime] = mapped_column(UTCDateTime(), default=utcnow)
    started_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime(), nullable=True)
    finished_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime(), nullable=True)
    heartbeat_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime(), nullable=True)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    inputs: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    # A digest of ``inputs`` (inputs_key()), so that finding a queued twin of a new
    # job is one indexed lookup, not a scan of every queued job's inputs.
    inputs_key: Mapped[str | None] = mapped_column(String(64), nullable=True)
    result: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    created_by: Mapped[int | None] = mapped_column(
        ForeignKey("users.id", ondelete="SET NULL"), nullable=True
    )
    celery_task_id: Mapped[str | None] = mapped_column(String(64), nullable=True)
    cancel_requested: Mapped[bool] = mapped_column(Boolean, default=False)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    # "<project>:<model kind>" while a training job is queued or running, else NULL.
    # The unique constraint makes "one training job per project and kind" hold even
    # when two requests race; NULLs never collide.
    exclusive_key: Mapped[str | None] = mapped_column(String(80), nullable=True, unique=True)
    # The job this one retries, if any.
    retry_of: Mapped[int | None] = mapped_column(Integer, nullable=True)
    # Which worker runs it (host:pid), for the operator.
    worker: Mapped[str | None] = mapped_column(String(200), nullable=True)
