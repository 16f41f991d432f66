"""Predictions: idempotent writes keyed by (image, model version) and reads. The
predict job and what queues it live in ``app.flows.predicting``."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from sqlalchemy import delete, select
from sqlalchemy.dialects.postgresql import insert as pg_insert
from sqlalchemy.dialects.sqlite import insert as sqlite_insert
from sqlalchemy.orm import Session

from app.db import utcnow
from app.images.models import Image
from app.predictions.models import Prediction
from ml.metrics import cell_counts, percent_cover

# Percent figures carry the exports' precision (cover-per-image.csv).
COVER_DECIMALS = 4


def image_uncertainty(probs: np.ndarray) -> float:
    """The mean per-cell entropy of (cells, C) probabilities divided by log(C): 0 when
    every cell is certain, 1 when every cell is uniform."""
    probs = np.asarray(probs, dtype=np.float64)
    classes = probs.shape[1]
    clipped = np.clip(probs, 1e-12, 1.0)
    entropy = -(clipped * np.log(clipped)).sum(axis=1)
    uncertainty = float(entropy.mean() / math.log(classes)) if classes > 1 else 0.0
    return min(1.0, max(0.0, uncertainty))


def grid_summary(probs: np.ndarray, rows: int, cols: int) -> dict[str, Any]:
    """Per-cell labels and the image's uncertainty (``image_uncertainty``) from
    (rows*cols, C) probabilities; margin is the mean gap between the two most probable
    classes."""
    probs = np.asarray(probs, dtype=np.float64)
    classes = probs.shape[1]
    uncertainty = image_uncertainty(probs)
    top2 = np.sort(probs, axis=1)[:, -2:] if classes > 1 else np.ones((len(probs), 2))
    margin = float((top2[:, -1] - top2[:, 0]).mean()) if classes > 1 else 1.0
    labels = probs.argmax(axis=1).reshape(rows, cols)
    grid = probs.reshape(rows, cols, classes)
    return {
        "probs": [[[round(float(p), 5) for p in cell] for cell in row] for row in grid],
        "labels": labels.tolist(),
        "uncertainty": uncertainty,
        "margin": min(1.0, max(0.0, margin)),
    }


def cover_summary(labels: Sequence[int], classes: Sequence[str]) -> dict[str, Any]:
    """Cells and percent cover per class of one predicted grid (``ml.metrics``, as the
    cover exports count them: every cell counts the same). A model never answers
    Unclassified (only a reviewer marks a cell so), so its count is 0 here."""
    counts = cell_counts(np.asarray(labels, dtype=np.int64), len(classes))
    shares = percent_cover(np.asarray(labels, dtype=np.int64), len(classes))
    return {
        "cells": int(counts.sum()),
        "classes": [
            {"name": name, "cells": int(count), "percent": round(float(share), COVER_DECIMALS)}
            for name, count, share in zip(classes, counts, shares, strict=True)
        ],
        "unclassified": {"cells": 0, "percent": 0.0},
    }


def upsert_prediction(
    session: Session,
    image_id: int,
    model_version_id: int,
    rows: int,
    cols: int,
    probs: np.ndarray,
    novelty: dict[str, Any] | None = None,
) -> None:
    """Insert or replace the prediction of (image, version): re-running a predict task
    rewrites the same row instead of adding one."""
    values = {
        "image_id": image_id,
        "model_version_id": model_version_id,
        "rows": rows,
        "cols": cols,
        **grid_summary(probs, rows, cols),
        "novelty": novelty,
        "created_at": utcnow(),
    }
    dialect = session.get_bind().dialect.name
    if dialect not in ("postgresql", "sqlite"):  # pragma: no cover - the two supported backends
        raise RuntimeError(f"unsupported database {dialect}")
    insert = pg_insert if dialect == "postgresql" else sqlite_insert
    stmt: Any = insert(Prediction).values(**values)
    update = {
        k: stmt.excluded[k]
        for k in (
            "rows",
            "cols",
            "probs",
            "labels",
            "uncertainty",
            "margin",
            "novelty",
            "created_at",
        )
    }
    session.execute(
        stmt.on_conflict_do_update(index_elements=["image_id", "model_version_id"], set_=update)
    )


def list_for_image(session: Session, image_id: int) -> list[Prediction]:
    return list(
        session.scalars(
            select(Prediction).where(Prediction.image_id == image_id).order_by(Prediction.id.desc())
        )
    )


def list_for_project(
    session: Session,
    project_id: int,
    model_version_id: int | None = None,
    min_uncertainty: float | None = None,
    max_uncertainty: float | None = None,
    limit: int = 100,
    after_id: int | None = None,
) -> list[Prediction]:
    query = (
        select(Prediction)
        .join(Image, Image.id == Prediction.image_id)
        .where(Image.project_id == project_id)
    )
    if model_version_id is not None:
        query = query.where(Prediction.model_version_id == model_version_id)
    if min_uncertainty is not None:
        query = query.where(Prediction.uncertainty >= min_uncertainty)
    if max_uncertainty is not None:
        query = query.where(Prediction.uncertainty <= max_uncertainty)
    if after_id is not None:
        query = query.where(Prediction.id > after_id)
    return list(session.scalars(query.order_by(Prediction.id).limit(limit)))


def delete_for_version(session: Session, model_version_id: int) -> int:
    result = session.execute(
        delete(Prediction).where(Prediction.model_version_id == model_version_id)
    )
    return int(getattr(result, "rowcount", 0) or 0)
