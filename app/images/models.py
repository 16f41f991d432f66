"""Survey images: one row per uploaded file per project, keyed by content hash, and the
surveys (visits) images belong to."""

from __future__ import annotations

import datetime as dt

from sqlalchemy import (
    BigInteger,
    Date,
    Float,
    ForeignKey,
    Index,
    Integer,
    String,
    UniqueConstraint,
)
from sqlalchemy.orm import Mapped, mapped_column

from app.db import Base, UTCDateTime, utcnow


class Survey(Base):
    """One visit of a project's sites: named (often by its date), dated when known."""

    __tablename__ = "surveys"
    __table_args__ = (UniqueConstraint("project_id", "name"), {"sqlite_autoincrement": True})

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    project_id: Mapped[int] = mapped_column(ForeignKey("projects.id", ondelete="CASCADE"))
    name: Mapped[str] = mapped_column(String(200))
    # The day of the visit; None for a named visit nobody dated (trends order those last).
    date: Mapped[dt.date | None] = mapped_column(Date, nullable=True)
    created_at: Mapped[dt.datetime] = mapped_column(UTCDateTime(), default=utcnow)


class Image(Base):
    __tablename__ = "images"
    __table_args__ = (
        UniqueConstraint("project_id", "sha256"),
        # Keyset pages: WHERE project_id = ? AND id > ? ORDER BY id.
        Index("ix_images_project_id_id", "project_id", "id"),
        Index("ix_images_project_id_site", "project_id", "site"),
        Index("ix_images_project_id_original_filename", "project_id", "original_filename"),
        Index("ix_images_survey_id", "survey_id"),
        {"sqlite_autoincrement": True},
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    project_id: Mapped[int] = mapped_column(ForeignKey("projects.id", ondelete="CASCADE"))
    # The storage key: SHA-256 of the file's bytes (hex).
    sha256: Mapped[str] = mapped_column(String(64), index=True)
    original_filename: Mapped[str] = mapped_column(String(255))
    # The folder the file came from inside the uploaded tree ("site-a/Ferny"); None when
    # sent on its own. It tells same-named files from different folders apart.
    folder: Mapped[str | None] = mapped_column(String(255), nullable=True)
    width: Mapped[int] = mapped_column(Integer)
    height: Mapped[int] = mapped_column(Integer)
    size_bytes: Mapped[int] = mapped_column(BigInteger)
    mime: Mapped[str] = mapped_column(String(100))
    site: Mapped[str | None] = mapped_column(String(200), nullable=True)
    latitude: Mapped[float | None] = mapped_column(Float, nullable=True)
    longitude: Mapped[float | None] = mapped_column(Float, nullable=True)
    depth: Mapped[float | None] = mapped_column(Float, nullable=True)
    taken_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime(), nullable=True)
    survey_id: Mapped[int | None] = mapped_column(
        ForeignKey("surveys.id", ondelete="SET NULL"), nullable=True
    )
    # The transect within the site and survey (a line the diver swam), when there is one.
    transect: Mapped[str | None] = mapped_column(String(200), nullable=True)
    uploaded_by: Mapped[int | None] = mapped_column(
        ForeignKey("users.id", ondelete="SET NULL"), nullable=True
    )
    created_at: Mapped[dt.datetime] = mapped_column(UTCDateTime(), default=utcnow)
    # Bumped on every change of this image's patch labels (optimistic concurrency).
    labels_version: Mapped[int] = mapped_column(Integer, default=0)
    # Why no model can map this photo (app.images.mappable): "too_small" for its grid,
    # or "unreadable" once a predict job found its stored file does not decode; None
    # for every photo that can be predicted. The reason is the sentence people see.
    unmappable: Mapped[str | None] = mapped_column(String(16), nullable=True)
    unmappable_reason: Mapped[str | None] = mapped_column(String(300), nullable=True)
