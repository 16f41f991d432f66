"""Worker heartbeats: which queues have a live worker right now."""

from __future__ import annotations

import datetime as dt
from typing import Any

from sqlalchemy import JSON, Integer, String
from sqlalchemy.orm import Mapped, mapped_column

from app.db import Base, UTCDateTime, utcnow


class WorkerHeartbeat(Base):
    """One row per running worker process, refreshed while it runs, removed at shutdown."""

    __tablename__ = "worker_heartbeats"

    # "<celery node name>#<pid>": a restarted worker is a new row; old rows age out.
    worker_id: Mapped[str] = mapped_column(String(255), primary_key=True)
    hostname: Mapped[str] = mapped_column(String(255))
    queues: Mapped[list[Any]] = mapped_column(JSON, default=list)
    device: Mapped[str] = mapped_column(String(255), default="")
    started_at: Mapped[dt.datetime] = mapped_column(UTCDateTime(), default=utcnow)
    seen_at: Mapped[dt.datetime] = mapped_column(UTCDateTime(), default=utcnow, index=True)
    pid: Mapped[int] = mapped_column(Integer, default=0)
