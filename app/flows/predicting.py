"""Prediction: the predict job, and the one path that keeps stored predictions in step
with what serves a project (``refresh_predictions``), used after uploads, imports,
promotions, rollbacks, new ensembles and trainings."""

from __future__ import annotations

import logging
from collections.abc import Iterator, Sequence
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from app import queue as queues
from app.config import Settings
from app.flows import calibration, notify
from app.flows.training_data import JobInputError, job_params, project_of, storage
from app.images import mappable
from app.images.models import Image
from app.jobs import service as jobs
from app.jobs.models import Job, JobKind
from app.jobs.params import PredictParams
from app.jobs.runner import JobHandle
from app.modelversions import service as registry
from app.modelversions.models import ModelVersion
from app.predictions.models import Prediction
from app.predictions.service import upsert_prediction
from app.queue import QueueClient, QueueUnavailable
from app.serving import predictors
from app.serving.service import ensure_version, runnable_members, serving
from ml.errors import GridError, ImageError

log = logging.getLogger(__name__)

PREDICT_BATCH = 16


def _batches(items: Sequence[int], size: int) -> Iterator[Sequence[int]]:
    for start in range(0, len(items), size):
        yield items[start : start + size]


def predict_version(session: Session, project_id: int, version_id: int | None) -> ModelVersion:
    """The version a predict job writes: the given one, else what serves the project."""
    if version_id is not None:
        try:
            return registry.get_version(session, project_id, version_id)
        except registry.RegistryError:
            raise JobInputError(f"model version {version_id} not found in this project") from None
    answer = ensure_version(session, serving(session, project_id), None)
    if answer.version is None:
        raise JobInputError(
            "the project has no active model yet: press Train, or promote a model version"
        )
    return answer.version


def _predicted_message(result: dict[str, Any]) -> str:
    """How a predict job ended, in words: what was predicted, and what was left out."""
    predicted, cannot, failed = result["predicted"], result["cannot_map"], len(result["failed"])
    skipped = result["skipped_existing"]
    asked = predicted + failed  # the photos tried that a model can map
    if asked == 0 and cannot and not skipped:
        noun = "photo" if cannot == 1 else "photos"
        return (
            f"Nothing to predict: the {cannot} {noun} asked for cannot be mapped "
            "(too small for the grid or unreadable); the gallery says why"
        )
    parts = [f"Predicted {predicted} of {asked} images"]
    if asked == 0:
        parts = ["Nothing new to predict" if skipped else "Nothing to predict: no photos"]
    if skipped:
        parts.append(f"{skipped} already predicted")
    if cannot:
        parts.append(f"{cannot} cannot be mapped (the gallery says why)")
    if failed:
        parts.append(f"{failed} failed")
    head, *rest = parts
    return head + (": " if asked == 0 else "; ") + "; ".join(rest) if rest else head


def _mark_unmappable(session: Session, image: Image, exc: Exception, rows: int, cols: int) -> bool:
    """Mark ``image`` when ``exc`` says its photo can never be mapped (a file that does
    not decode never will: the key is its content); False for other failures."""
    if not isinstance(exc, GridError | ImageError):
        return False
    # The decoder names its input first ("<bytes>: corrupt ..."): people need the rest.
    detail = str(exc).split(": ", 1)[-1]
    if isinstance(exc, GridError):
        mappable.mark_too_small(image, rows, cols)
        if image.unmappable is None:  # the file is smaller than the size its row holds
            mappable.mark(image, mappable.TOO_SMALL, f"Too small to map: {detail}.")
    else:
        mappable.mark(image, mappable.UNREADABLE, mappable.unreadable_reason(detail))
    session.add(image)
    return True


def run_predict(session: Session, job: Job, handle: JobHandle) -> dict[str, Any]:
    """The predict job: the given images (or all of the project's) with one version.

    Photos no model can map are left out and counted (``cannot_map``); one found
    unreadable here is marked so. Predictions are committed a batch at a time and
    upserted, so a re-delivered task picks up where the last one stopped and never
    writes a row twice."""
    params = job_params(job, PredictParams)
    version = predict_version(session, job.project_id, params.model_version_id)
    query = select(Image.id, Image.unmappable).where(Image.project_id == job.project_id)
    if params.image_ids is not None:
        query = query.where(Image.id.in_(params.image_ids))
    rows = session.execute(query.order_by(Image.id)).all()
    image_ids = [image_id for image_id, unmappable in rows if unmappable is None]
    skipped = 0
    if params.skip_existing and image_ids:
        done = set(
            session.scalars(
                select(Prediction.image_id).where(
                    Prediction.model_version_id == version.id, Prediction.image_id.in_(image_ids)
                )
            )
        )
        skipped = len(done)
        image_ids = [i for i in image_ids if i not in done]
    members = runnable_members(session, version)
    project = project_of(session, job.project_id)
    session.commit()
    total = len(image_ids)
    result: dict[str, Any] = {
        "model_version_id": version.id,
        "predicted": 0,
        "skipped_existing": skipped,
        "cannot_map": len(rows) - len(image_ids) - skipped,
        "failed": [],
    }
    if total == 0:
        handle.report(1.0, "done", _predicted_message(result), force=True)
        return result
    handle.report(0.0, "loading model", f"model version {version.id}", force=True)
    predictor = predictors.predictor_for(
        members, project.grid_rows, project.grid_cols, handle.settings
    )
    store = storage(handle.settings)
    handle.report(0.0, "checking confidence", "against reviewed cells set aside for scoring")
    temperature = calibration.refit(session, project, version, predictor, store)
    done_count = 0
    left_out = result["cannot_map"]
    for batch in _batches(image_ids, PREDICT_BATCH):
        handle.check_cancel()
        images = list(session.scalars(select(Image).where(Image.id.in_(list(batch)))))
        # On an object store each read is a round trip: the batch's reads start together.
        with store.prefetch(image.sha256 for image in images) as read:
            for image in images:
                try:
                    prediction = predictor.predict(
                        read(image.sha256), name=str(image.id)
                    ).at_temperature(temperature)
                except Exception as exc:  # one bad file must not sink the whole job
                    log.warning("predict image %s failed: %s", image.id, exc)
                    if _mark_unmappable(session, image, exc, project.grid_rows, project.grid_cols):
                        result["cannot_map"] += 1
                    else:
                        result["failed"].append({"image_id": image.id, "error": str(exc)[:300]})
                    continue
                upsert_prediction(
                    session,
                    image.id,
                    version.id,
                    prediction.rows,
                    prediction.cols,
                    prediction.probs,
                    prediction.novelty,
                )
                done_count += 1
        session.commit()
        handle.report(
            (done_count + len(result["failed"]) + result["cannot_map"] - left_out) / total,
            "predicting",
            f"{done_count}/{total} images",
        )
    result["predicted"] = done_count
    handle.report(1.0, "done", _predicted_message(result), force=True)
    notify.images_predicted(session, job, result, handle.settings)
    return result


def predict_inputs(version_id: int, image_ids: Sequence[int] | None) -> dict[str, Any]:
    """A predict job's inputs for one version, skipping images it already predicted."""
    params = PredictParams(
        model_version_id=version_id,
        image_ids=sorted(set(image_ids)) if image_ids is not None else None,
        skip_existing=True,
    )
    return params.model_dump(mode="json", exclude_none=True)


def refresh_predictions(
    session: Session,
    project_id: int,
    user_id: int | None,
    settings: Settings,
    image_ids: Sequence[int] | None = None,
    queue: QueueClient | None = None,
) -> list[int]:
    """Queue what makes the stored predictions match what serves the project now: a
    predict job for the serving version and, for an ensemble, one per member (the
    review queue compares them). ``image_ids`` None means every image. Returns the job
    ids (an identical job already queued counts); none when nothing serves yet or the
    broker is down, since what triggered it (an upload, a promotion) must not fail."""
    answer = ensure_version(session, serving(session, project_id), user_id)
    if image_ids is not None and not image_ids:
        return []
    ids: list[int] = []
    for version_id in answer.stored_version_ids:
        try:
            job = jobs.submit_job(
                session,
                queue or queues.get_queue_client(settings),
                project_id=project_id,
                kind=JobKind.predict.value,
                inputs=predict_inputs(version_id, image_ids),
                user_id=user_id,
            )
        except jobs.JobConflict as exc:
            job = exc.existing
        except QueueUnavailable:
            log.warning("predictions for project %s not queued: broker down", project_id)
            return ids
        ids.append(job.id)
    return ids


def on_images_uploaded(
    session: Session,
    project_id: int,
    image_ids: Sequence[int],
    user_id: int | None,
    settings: Settings,
    queue: QueueClient | None = None,
) -> list[int]:
    """After an upload: predict the new images with what serves the project (those no
    model can map are left out: a job for them alone would predict nothing)."""
    if image_ids:
        image_ids = list(
            session.scalars(select(Image.id).where(Image.id.in_(image_ids), mappable.MAPPABLE))
        )
    if not image_ids:
        return []
    return refresh_predictions(session, project_id, user_id, settings, image_ids, queue)
