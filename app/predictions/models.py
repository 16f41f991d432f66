"""Predictions: one grid of class probabilities per image per model version."""

from __future__ import annotations

import datetime as dt
from typing import Any

from sqlalchemy import JSON, Float, ForeignKey, Index, Integer, UniqueConstraint
from sqlalchemy.orm import Mapped, mapped_column

from app.db import Base, UTCDateTime, utcnow


class Prediction(Base):
    __tablename__ = "predictions"
    # Writes are idempotent: a re-delivered predict task upserts on this key.
    __table_args__ = (
        UniqueConstraint("image_id", "model_version_id"),
        Index("ix_predictions_model_version_id", "model_version_id"),
        {"sqlite_autoincrement": True},
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    image_id: Mapped[int] = mapped_column(ForeignKey("images.id", ondelete="CASCADE"))
    model_version_id: Mapped[int] = mapped_column(
        ForeignKey("model_versions.id", ondelete="CASCADE")
    )
    rows: Mapped[int] = mapped_column(Integer)
    cols: Mapped[int] = mapped_column(Integer)
    # probs[r][c] = class probabilities of cell (r, c); labels[r][c] = argmax.
    probs: Mapped[list[Any]] = mapped_column(JSON)
    labels: Mapped[list[Any]] = mapped_column(JSON)
    # Mean per-cell entropy of the probabilities, normalised to 0..1 by log(C).
    uncertainty: Mapped[float] = mapped_column(Float, index=True)
    # Mean margin between the two most probable classes (1 = certain).
    margin: Mapped[float] = mapped_column(Float)
    # How unlike the model's training photos the image is (ml.novelty); None before it.
    novelty: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    created_at: Mapped[dt.datetime] = mapped_column(UTCDateTime(), default=utcnow)
