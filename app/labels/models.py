"""Image-level labels, reviewed patch labels and the audit trail of every change.

Labels are class indices into the project's class list (0 = background).
"""

from __future__ import annotations

import datetime as dt
import enum

from sqlalchemy import Boolean, ForeignKey, Index, Integer, String, UniqueConstraint
from sqlalchemy.orm import Mapped, mapped_column

from app.db import Base, UTCDateTime, utcnow

# The reviewed label of a cell nobody can classify (a fish, the frame), where the project
# allows it: never a class, so training, metrics and cover leave such cells out.
UNCLASSIFIED = -1
UNCLASSIFIED_NAME = "Unclassified"


class LabelSource(enum.StrEnum):
    human = "human"
    model = "model"


class ImageLabel(Base):
    __tablename__ = "image_labels"
    __table_args__ = {"sqlite_autoincrement": True}

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    # One current label per image.
    image_id: Mapped[int] = mapped_column(ForeignKey("images.id", ondelete="CASCADE"), unique=True)
    label: Mapped[int] = mapped_column(Integer, index=True)
    set_by: Mapped[int | None] = mapped_column(
        ForeignKey("users.id", ondelete="SET NULL"), nullable=True
    )
    set_at: Mapped[dt.datetime] = mapped_column(UTCDateTime(), default=utcnow)


class PatchLabel(Base):
    __tablename__ = "patch_labels"
    __table_args__ = (UniqueConstraint("image_id", "row", "col"), {"sqlite_autoincrement": True})

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    image_id: Mapped[int] = mapped_column(ForeignKey("images.id", ondelete="CASCADE"))
    row: Mapped[int] = mapped_column(Integer)
    col: Mapped[int] = mapped_column(Integer)
    label: Mapped[int] = mapped_column(Integer)
    reviewed_by: Mapped[int | None] = mapped_column(
        ForeignKey("users.id", ondelete="SET NULL"), nullable=True
    )
    reviewed_at: Mapped[dt.datetime] = mapped_column(UTCDateTime(), default=utcnow)
    source: Mapped[str] = mapped_column(String(10), default=LabelSource.human.value)
    # Plain integers: model versions and predictions live in the workers' domain.
    model_version_id: Mapped[int | None] = mapped_column(Integer, nullable=True)
    # True when a reviewer accepted the model's prediction for this cell unchanged.
    from_prediction: Mapped[bool] = mapped_column(Boolean, default=False)
    # The point import (CoralNet or points CSV) this human label came from, until a
    # reviewer changes the cell.
    point_import_id: Mapped[int | None] = mapped_column(
        ForeignKey("point_imports.id", ondelete="SET NULL"), nullable=True, index=True
    )


# Reviewed cells that carry a class (not UNCLASSIFIED): what training and scoring read.
CLASSIFIED_CELL = PatchLabel.label >= 0


class LabelEvent(Base):
    """One change of an image label (row/col null) or of one patch label."""

    __tablename__ = "label_events"
    __table_args__ = (
        Index("ix_label_events_image_id_id", "image_id", "id"),
        # What changed since a training started (the retraining thresholds).
        Index("ix_label_events_project_id_created_at", "project_id", "created_at"),
        {"sqlite_autoincrement": True},
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    project_id: Mapped[int] = mapped_column(
        ForeignKey("projects.id", ondelete="CASCADE"), index=True
    )
    image_id: Mapped[int] = mapped_column(ForeignKey("images.id", ondelete="CASCADE"))
    row: Mapped[int | None] = mapped_column(Integer, nullable=True)
    col: Mapped[int | None] = mapped_column(Integer, nullable=True)
    old_label: Mapped[int | None] = mapped_column(Integer, nullable=True)
    new_label: Mapped[int | None] = mapped_column(Integer, nullable=True)
    source: Mapped[str] = mapped_column(String(10), default=LabelSource.human.value)
    model_version_id: Mapped[int | None] = mapped_column(Integer, nullable=True)
    user_id: Mapped[int | None] = mapped_column(
        ForeignKey("users.id", ondelete="SET NULL"), nullable=True
    )
    created_at: Mapped[dt.datetime] = mapped_column(UTCDateTime(), default=utcnow)
    # Version of the image's patch labels after this change (cells only).
    labels_version: Mapped[int | None] = mapped_column(Integer, nullable=True)
