"""Batch prediction jobs: ordinary ``predict`` jobs of the job service over stored
images, their results read back from the predictions table."""

from __future__ import annotations

import datetime as dt
import json
from collections.abc import Sequence
from typing import Any

import numpy as np
from pydantic import ValidationError
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.auth import service as auth_service
from app.auth.models import Role, User
from app.db import utcnow
from app.errors import ProblemError
from app.images.models import Image
from app.inference.choice import member_project
from app.inference.schemas import BatchJob, BatchRequest
from app.jobs import service as jobs
from app.jobs.models import Job, JobKind, JobState
from app.modelversions.models import ModelVersion
from app.predictions.models import Prediction
from app.predictions.service import cover_summary
from app.projects.models import Project
from app.serving import service as serving_service
from ml.grid import grid_cells

BATCH_SOURCE = "predict_api"


def parse_request(raw: bytes, max_images: int) -> BatchRequest:
    """A JSON batch request, its first problem answered 422 (413 over the image limit)."""
    try:
        parsed = BatchRequest.model_validate(json.loads(raw or b"null"))
    except ValidationError as exc:
        error = exc.errors()[0]
        where = ".".join(str(p) for p in error["loc"])
        raise ProblemError(422, f"{where}: {error['msg']}" if where else error["msg"]) from None
    except ValueError:
        raise ProblemError(422, "invalid JSON") from None
    check_batch_size(len(parsed.image_ids), max_images)
    return parsed


def check_batch_size(count: int, max_images: int) -> None:
    if count > max_images:
        raise ProblemError(413, f"at most {max_images} images per batch job")


def writable_project(session: Session, user: User, project_id: int, needs: str) -> Project:
    """The project, for a caller with at least the annotator role (``needs`` says why)."""
    project = member_project(session, user, project_id)
    if not can_write(session, user, project.id):
        raise ProblemError(403, f"{needs} needs the annotator role")
    return project


def submit_stored(
    session: Session, queue: Any, user: User, request: BatchRequest, version_id: int | None
) -> Job:
    """A predict job over images already stored in the project."""
    project = writable_project(session, user, request.project_id, "batch prediction")
    ids = check_image_ids(session, project, request.image_ids)
    version = batch_version(session, project.id, version_id, user)
    return submit_batch(session, queue, project, user, ids, version)


def job_out(job: Job, ttl_s: int) -> BatchJob:
    inputs = job.inputs or {}
    return BatchJob(
        id=job.id,
        project_id=job.project_id,
        state=job.state,
        progress=job.progress,
        message=job.message,
        error=job.error,
        model_version_id=inputs.get("model_version_id"),
        image_ids=list(inputs.get("image_ids") or []),
        uploads=inputs.get("uploads"),
        created_at=job.created_at,
        finished_at=job.finished_at,
        results_expire_at=expires_at(job, ttl_s),
        results_url=f"/api/v1/predict/jobs/{job.id}/results",
    )


def batch_version(
    session: Session, project_id: int, version_id: int | None, user: User
) -> ModelVersion:
    """One registry version for a predict job (its predictions are stored per version):
    the given one, else what serves the project (its ensemble row registered if new)."""
    if version_id is not None:
        version = session.get(ModelVersion, version_id)
        if version is None or version.project_id != project_id:
            raise ProblemError(404, f"model version {version_id} not found")
        return version
    answer = serving_service.ensure_version(
        session, serving_service.serving(session, project_id), user.id
    )
    if answer.version is None:
        raise ProblemError(
            422,
            f"project {project_id} has no active model: press Train, promote a model "
            "version or pass model_version_id",
        )
    return answer.version


def submit_batch(
    session: Session,
    queue: Any,
    project: Project,
    user: User,
    image_ids: Sequence[int],
    version: ModelVersion,
    uploads: list[dict[str, Any]] | None = None,
) -> Job:
    unique = sorted(set(int(i) for i in image_ids))
    try:
        return jobs.submit_job(
            session,
            queue,
            project_id=project.id,
            kind=JobKind.predict.value,
            inputs={
                "image_ids": unique,
                "model_version_id": version.id,
                # Stored predictions of this version are the same; no need to redo them.
                "skip_existing": True,
                "source": BATCH_SOURCE,
                **({"uploads": uploads} if uploads is not None else {}),
            },
            user_id=user.id,
        )
    except jobs.JobError as exc:
        raise ProblemError(exc.status, exc.detail) from None


def check_image_ids(session: Session, project: Project, image_ids: Sequence[int]) -> list[int]:
    unique = sorted(set(image_ids))
    if any(not 1 <= i <= 2**31 - 1 for i in unique):
        raise ProblemError(422, "image_ids: ids are positive 32-bit integers")
    found = set(
        session.scalars(
            select(Image.id).where(Image.project_id == project.id, Image.id.in_(unique))
        )
    )
    missing = [i for i in unique if i not in found]
    if missing:
        shown = ", ".join(str(i) for i in missing[:5]) + (", ..." if len(missing) > 5 else "")
        raise ProblemError(
            404, f"{len(missing)} image id(s) not found in project {project.id}: {shown}"
        )
    return unique


def get_batch_job(session: Session, user: User, job_id: int) -> Job:
    """A predict job the caller can see (viewer of its project); others answer 404."""
    job = session.get(Job, job_id)
    if (
        job is None
        or job.kind != JobKind.predict.value
        or auth_service.effective_role(session, user, job.project_id) is None
    ):
        raise ProblemError(404, f"prediction job {job_id} not found")
    return job


def can_write(session: Session, user: User, project_id: int) -> bool:
    role = auth_service.effective_role(session, user, project_id)
    return role is not None and role.rank >= Role.annotator.rank


def expires_at(job: Job, ttl_s: int) -> dt.datetime | None:
    if job.finished_at is None:
        return None
    return job.finished_at + dt.timedelta(seconds=ttl_s)


def prediction_record(image: Image, row: Prediction, classes: list[str]) -> dict[str, Any]:
    """A stored prediction as the prediction JSON (see ml.image_prediction)."""
    rows, cols = int(row.rows), int(row.cols)
    probs = np.asarray(row.probs, dtype=np.float64).reshape(rows * cols, -1)
    labels = probs.argmax(axis=1)
    cells = grid_cells(image.width, image.height, rows, cols)
    return {
        "image": image.original_filename,
        "image_id": image.id,
        "width": image.width,
        "height": image.height,
        "rows": rows,
        "cols": cols,
        "classes": list(classes),
        "patches": [
            {
                **cell.to_dict(),
                "label": classes[int(labels[i])]
                if int(labels[i]) < len(classes)
                else str(labels[i]),
                "probs": [float(p) for p in probs[i]],
            }
            for i, cell in enumerate(cells)
        ],
        # As POST /predict answers them; a class list that no longer fits: no cover.
        "cover": cover_summary(labels.tolist(), classes)
        if probs.shape[1] == len(classes)
        else None,
        "novelty": row.novelty,
    }


def batch_results(session: Session, job: Job, ttl_s: int) -> dict[str, Any]:
    if job.state != JobState.succeeded.value:
        if job.state in (JobState.failed.value, JobState.cancelled.value):
            raise ProblemError(
                409, f"prediction job {job.id} {job.state}: {job.error or job.message}"
            )
        raise ProblemError(
            409, f"prediction job {job.id} is {job.state} ({job.progress:.0%}); poll its status"
        )
    expiry = expires_at(job, ttl_s)
    if expiry is not None and utcnow() > expiry:
        raise ProblemError(
            410, f"results of prediction job {job.id} expired at {expiry.isoformat()}"
        )
    inputs = job.inputs or {}
    version_id = int(
        inputs.get("model_version_id") or (job.result or {}).get("model_version_id") or 0
    )
    image_ids = [int(i) for i in inputs.get("image_ids") or []]
    version = session.get(ModelVersion, version_id)
    classes = list(version.classes) if version is not None else []
    images = {
        image.id: image for image in session.scalars(select(Image).where(Image.id.in_(image_ids)))
    }
    stored = {
        row.image_id: row
        for row in session.scalars(
            select(Prediction).where(
                Prediction.model_version_id == version_id, Prediction.image_id.in_(image_ids)
            )
        )
    }
    items = [
        prediction_record(images[i], stored[i], classes)
        for i in image_ids
        if i in images and i in stored
    ]
    missing = [i for i in image_ids if i not in images or i not in stored]
    return {
        "job_id": job.id,
        "model_version_id": version_id,
        "expires_at": expiry,
        "items": items,
        "failed": list((job.result or {}).get("failed", [])),
        "missing": missing,
        "uploads": inputs.get("uploads"),
    }
