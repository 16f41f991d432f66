"""A project's retraining policy: when training starts by itself, what is held out, and
when a new model replaces the active one. A project without a row uses the defaults."""

from __future__ import annotations

import datetime as dt
import enum
from typing import Any

from sqlalchemy import JSON, Boolean, Float, ForeignKey, Integer, String, UniqueConstraint
from sqlalchemy.orm import Mapped, mapped_column

from app.db import Base, UTCDateTime, utcnow
from ml.kinds import ENSEMBLE_MEMBERS

DEFAULT_MIN_NEW_CELLS = 200
DEFAULT_MIN_NEW_IMAGE_LABELS = 50
# One image in five is held out for scoring (DEFAULT_HELD_OUT_SHARE), so five newly
# reviewed images add, on average, one image to score the new model on and four to
# train it: the smallest batch that both teaches and tests something new.
DEFAULT_MIN_NEW_REVIEWED_IMAGES = 5
DEFAULT_HELD_OUT_SHARE = 0.2
# However small the share, this many images are set aside for scoring (while the project
# has four times as many, so most photos still train): a share of a small project holds
# out 0 or 1 image by chance, and a single photo's cells are too alike to tell two
# models apart by a one-point margin.
MIN_HELD_OUT_IMAGES = 3
DEFAULT_PROMOTE_MARGIN_F1_POINTS = 1.0
DEFAULT_KINDS = list(ENSEMBLE_MEMBERS)


class RetrainingMode(enum.StrEnum):
    manual = "manual"
    auto = "auto"


class RetrainingPolicy(Base):
    __tablename__ = "retraining_policies"

    project_id: Mapped[int] = mapped_column(
        ForeignKey("projects.id", ondelete="CASCADE"), primary_key=True
    )
    # A new project retrains by itself after a review batch; "manual" is by hand.
    mode: Mapped[str] = mapped_column(String(16), default=RetrainingMode.auto.value)
    # Freeze: no automatic training and no automatic promotion (manual actions still work).
    frozen: Mapped[bool] = mapped_column(Boolean, default=False)
    min_new_cells: Mapped[int] = mapped_column(Integer, default=DEFAULT_MIN_NEW_CELLS)
    min_new_image_labels: Mapped[int] = mapped_column(Integer, default=DEFAULT_MIN_NEW_IMAGE_LABELS)
    # Images with newly reviewed cells: whichever threshold passes first starts a training.
    min_new_reviewed_images: Mapped[int] = mapped_column(
        Integer, default=DEFAULT_MIN_NEW_REVIEWED_IMAGES
    )
    # Model kinds trained automatically, and their job parameters (app.jobs.schemas.TrainParams).
    kinds: Mapped[list[str]] = mapped_column(JSON, default=lambda: list(DEFAULT_KINDS))
    train_params: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    held_out_share: Mapped[float] = mapped_column(Float, default=DEFAULT_HELD_OUT_SHARE)
    auto_promote: Mapped[bool] = mapped_column(Boolean, default=True)
    promote_margin_f1_points: Mapped[float] = mapped_column(
        Float, default=DEFAULT_PROMOTE_MARGIN_F1_POINTS
    )
    # The last automatic trigger: {"at", "reason", "jobs": {kind: job id}}.
    last_trigger: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    updated_at: Mapped[dt.datetime] = mapped_column(UTCDateTime(), default=utcnow)
    updated_by: Mapped[int | None] = mapped_column(
        ForeignKey("users.id", ondelete="SET NULL"), nullable=True
    )


class PseudoLabelCache(Base):
    """CLIP's verdict on every cell of one image for one labelling setup: computed once
    per (image content, ``ml.clip.pseudo_label.labelling_fingerprint``) and reused by
    every later pseudo-label run. The image label is not part of it: the cell label is
    re-decided from the cached winning group when the image's label changes."""

    __tablename__ = "pseudo_label_cache"
    __table_args__ = (UniqueConstraint("sha256", "fingerprint"), {"sqlite_autoincrement": True})

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    sha256: Mapped[str] = mapped_column(String(64))
    fingerprint: Mapped[str] = mapped_column(String(64))
    # [[row, col, group, {group: probability}], ...]
    cells: Mapped[list[Any]] = mapped_column(JSON, default=list)
    created_at: Mapped[dt.datetime] = mapped_column(UTCDateTime(), default=utcnow)
