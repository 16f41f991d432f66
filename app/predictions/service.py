"""Predictions: idempotent writes keyed by (image, model version), reads, the predict
job, and the hook the upload service calls for new images."""

from __future__ import annotations

import logging
import math
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
from sqlalchemy import delete, select
from sqlalchemy.dialects.postgresql import insert as pg_insert
from sqlalchemy.dialects.sqlite import insert as sqlite_insert
from sqlalchemy.orm import Session

from app.db import utcnow
from app.images.models import Image
from app.jobs.models import Job
from app.jobs.service import JobHandle
from app.modelversions.models import ModelVersion
from app.predictions.models import Prediction

log = logging.getLogger(__name__)

PREDICT_BATCH = 16


def grid_summary(probs: np.ndarray, rows: int, cols: int) -> dict[str, Any]:
    """Per-cell labels and the image's uncertainty from (rows*cols, C) probabilities.

    Uncertainty is the mean per-cell entropy divided by log(C) (0 = certain, 1 = uniform);
    margin is the mean gap between the two most probable classes."""
    probs = np.asarray(probs, dtype=np.float64)
    classes = probs.shape[1]
    clipped = np.clip(probs, 1e-12, 1.0)
    entropy = -(clipped * np.log(clipped)).sum(axis=1)
    uncertainty = float(entropy.mean() / math.log(classes)) if classes > 1 else 0.0
    top2 = np.sort(probs, axis=1)[:, -2:] if classes > 1 else np.ones((len(probs), 2))
    margin = float((top2[:, -1] - top2[:, 0]).mean()) if classes > 1 else 1.0
    labels = probs.argmax(axis=1).reshape(rows, cols)
    grid = probs.reshape(rows, cols, classes)
    return {
        "probs": [[[round(float(p), 5) for p in cell] for cell in row] for row in grid],
        "labels": labels.tolist(),
        "uncertainty": min(1.0, max(0.0, uncertainty)),
        "margin": min(1.0, max(0.0, margin)),
    }


def upsert_prediction(
    session: Session, image_id: int, model_version_id: int, rows: int, cols: int, probs: np.ndarray
) -> None:
    """Insert or replace the prediction of (image, version): re-running a predict task
    rewrites the same row instead of adding one."""
    values = {
        "image_id": image_id,
        "model_version_id": model_version_id,
        "rows": rows,
        "cols": cols,
        **grid_summary(probs, rows, cols),
        "created_at": utcnow(),
    }
    dialect = session.get_bind().dialect.name
    if dialect not in ("postgresql", "sqlite"):  # pragma: no cover - the two supported backends
        raise RuntimeError(f"unsupported database {dialect}")
    insert = pg_insert if dialect == "postgresql" else sqlite_insert
    stmt: Any = insert(Prediction).values(**values)
    update = {
        k: stmt.excluded[k]
        for k in ("rows", "cols", "probs", "labels", "uncertainty", "margin", "created_at")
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


# ------------------------------------------------------------------ predict job


def _batches(items: Sequence[int], size: int) -> Iterator[Sequence[int]]:
    for start in range(0, len(items), size):
        yield items[start : start + size]


def run_predict(session: Session, job: Job, handle: JobHandle) -> dict[str, Any]:
    """The predict job: the given images (or all of the project's) with one version.

    Predictions are committed a batch at a time and upserted, so a re-delivered task
    picks up where the last one stopped and never writes a row twice."""
    from app.modelversions import service as models

    params = job.inputs or {}
    version = models.resolve_version(session, job.project_id, params.get("model_version_id"))
    image_ids = params.get("image_ids")
    if image_ids is None:
        image_ids = list(
            session.scalars(
                select(Image.id).where(Image.project_id == job.project_id).order_by(Image.id)
            )
        )
    else:
        image_ids = list(
            session.scalars(
                select(Image.id)
                .where(Image.project_id == job.project_id, Image.id.in_(image_ids))
                .order_by(Image.id)
            )
        )
    skipped = 0
    if params.get("skip_existing", True) and image_ids:
        done = set(
            session.scalars(
                select(Prediction.image_id).where(
                    Prediction.model_version_id == version.id, Prediction.image_id.in_(image_ids)
                )
            )
        )
        skipped = len(done)
        image_ids = [i for i in image_ids if i not in done]
    session.commit()
    total = len(image_ids)
    result: dict[str, Any] = {
        "model_version_id": version.id,
        "predicted": 0,
        "skipped_existing": skipped,
        "failed": [],
    }
    if total == 0:
        return result
    handle.report(0.0, "loading model", f"model version {version.id}", force=True)
    project = models.project_of(session, job.project_id)
    predictor = models.predictor_for(session, version, project.grid_rows, project.grid_cols)
    storage = models.storage()
    done_count = 0
    for batch in _batches(image_ids, PREDICT_BATCH):
        handle.check_cancel()
        images = list(session.scalars(select(Image).where(Image.id.in_(list(batch)))))
        with storage.prefetch(image.sha256 for image in images) as read:
            for image in images:
                try:
                    prediction = predictor.predict(read(image.sha256), name=str(image.id))
                except Exception as exc:  # one bad file must not sink the whole job
                    log.warning("predict image %s failed: %s", image.id, exc)
                    result["failed"].append({"image_id": image.id, "error": str(exc)[:300]})
                    continue
                upsert_prediction(
                    session,
                    image.id,
                    version.id,
                    prediction.rows,
                    prediction.cols,
                    prediction.probs,
                )
                done_count += 1
        session.commit()
        handle.report(
            (done_count + len(result["failed"])) / total,
            "predicting",
            f"{done_count}/{total} images",
        )
    result["predicted"] = done_count
    return result


def queue_predictions(
    session: Session,
    version: ModelVersion,
    user_id: int | None,
    image_ids: Sequence[int] | None = None,
    queue: Any = None,
) -> int | None:
    """Queue a predict job with ``version`` for ``image_ids`` (all the project's images
    when None), skipping images it has already predicted. Returns the job id, or None
    when the broker is down: what triggered it (an upload, a promotion) never fails
    because prediction could not be queued."""
    from app.jobs import service as jobs
    from app.queue import QueueUnavailable, get_queue_client

    inputs: dict[str, Any] = {"model_version_id": version.id, "skip_existing": True}
    if image_ids is not None:
        inputs["image_ids"] = list(image_ids)
    try:
        job = jobs.submit_job(
            session,
            queue or get_queue_client(),
            project_id=version.project_id,
            kind="predict",
            inputs=inputs,
            user_id=user_id,
        )
    except QueueUnavailable:
        log.warning("predictions with version %s not queued: broker down", version.id)
        return None
    return job.id


def on_images_uploaded(
    session: Session, project_id: int, image_ids: Sequence[int], user_id: int | None
) -> int | None:
    """Hook for the upload service: predict new images when the project has an active
    model. Returns the job id, or None when there is no active model or the queue is down."""
    from app.modelversions import service as models

    if not image_ids:
        return None
    active = models.active_version(session, project_id)
    if active is None:
        return None
    return queue_predictions(session, active, user_id, image_ids)


__all__ = [
    "ModelVersion",
    "on_images_uploaded",
    "queue_predictions",
    "run_predict",
    "upsert_prediction",
]
