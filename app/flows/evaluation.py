"""Scoring model versions on reviewed cells: the evaluate job and the held-out scoring
after a training. Every score goes through ``app.retraining.service.score_predictions``
(``ml.metrics``), so all metrics share one key schema (``f1``, ``macro_f1``,
``binary_f1``, ``accuracy``, ``per_class``, ``cover_error``, ``confusion_matrix``,
``cells``)."""

from __future__ import annotations

from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.config import Settings
from app.db import utcnow
from app.flows.training_data import job_params, project_of, storage
from app.images.models import Image
from app.jobs.models import Job
from app.jobs.params import EvaluateParams
from app.jobs.runner import JobHandle
from app.labels.models import CLASSIFIED_CELL, PatchLabel
from app.modelversions import service as registry
from app.modelversions.models import ModelVersion
from app.projects.models import Project
from app.retraining.service import score_predictions
from app.serving import predictors
from app.serving.service import members_of, runnable_members

Truth = dict[int, dict[tuple[int, int], int]]


def trained_on(session: Session, version: ModelVersion) -> set[int]:
    """Ids of the images any of the version's models was trained on."""
    ids: set[int] = set()
    for member in members_of(session, version):
        ids.update(int(row[0]) for row in (member.training_set or {}).get("images", []))
    return ids


def reviewed_cells_outside(session: Session, project_id: int, exclude: set[int]) -> Truth:
    """Reviewed cells of the project's images not in ``exclude``, by image."""
    cells: Truth = {}
    rows = session.execute(
        select(PatchLabel.image_id, PatchLabel.row, PatchLabel.col, PatchLabel.label)
        .join(Image, Image.id == PatchLabel.image_id)
        .where(Image.project_id == project_id, CLASSIFIED_CELL)
    ).all()
    for image_id, row, col, label in rows:
        if image_id not in exclude:
            cells.setdefault(int(image_id), {})[(int(row), int(col))] = int(label)
    return cells


def score_version(
    session: Session,
    project: Project,
    version: ModelVersion,
    truth: Truth,
    settings: Settings,
    handle: JobHandle | None = None,
) -> dict[str, Any]:
    """The version's scores on ``truth`` (reviewed cells by image)."""
    predictor = predictors.predictor_for(
        runnable_members(session, version), project.grid_rows, project.grid_cols, settings
    )
    store = storage(settings)
    grids = {}
    images = list(session.scalars(select(Image).where(Image.id.in_(list(truth)))))
    for done, image in enumerate(images, start=1):
        if handle is not None:
            handle.report(done / len(images), "evaluating", f"{done}/{len(images)} images")
        grids[image.id] = predictor.predict(
            store.read_bytes(image.sha256), name=str(image.id)
        ).grid_labels()
    scores = score_predictions(truth, grids, project.class_names)
    scores["model_version_id"] = version.id
    return scores


def run_evaluate(session: Session, job: Job, handle: JobHandle) -> dict[str, Any]:
    """Score a version on the project's reviewed cells of images it was not trained on."""
    params = job_params(job, EvaluateParams)
    version = registry.get_version(session, job.project_id, params.model_version_id)
    project = project_of(session, job.project_id)
    cells = reviewed_cells_outside(session, job.project_id, trained_on(session, version))
    session.commit()
    summary: dict[str, Any] = {
        "held_out_images": len(cells),
        "held_out_cells": sum(len(c) for c in cells.values()),
        "evaluated_at": utcnow().isoformat(),
        "evaluate_job_id": job.id,
    }
    if cells:
        handle.report(0.0, "loading model", force=True)
        summary.update(score_version(session, project, version, cells, handle.settings, handle))
    else:
        summary["note"] = "no reviewed cells on images outside the training set; nothing to score"
    version = session.get(ModelVersion, version.id, populate_existing=True) or version
    version.metrics = {**(version.metrics or {}), "held_out": summary}
    return {"model_version_id": version.id, "metrics": summary}
