"""Read a project's images, labels and predictions as plain export records.

Images are read in keyset batches (by id), each batch with three ``IN`` queries for
its image labels, reviewed cells and predictions, so memory stays flat and the query
count is about 4 per 500 images however large the project.

Which prediction an export uses, per image: the one of the version that serves the
project (the caller passes it, from ``app.serving``), else the most recent prediction
of any version. Predictions made on another grid than the project's are ignored.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.exports.formats import (
    ExportImage,
    ExportPrediction,
    ExportProject,
    ImageRecord,
    ReviewedCell,
)
from app.images.models import Image, Survey
from app.labels.models import ImageLabel, PatchLabel
from app.modelversions.models import ModelVersion
from app.predictions.models import Prediction
from app.projects.models import Project
from app.serving.service import ServingError, members_of

BATCH_SIZE = 500


def export_project(project: Project) -> ExportProject:
    return ExportProject(
        id=project.id,
        name=project.name,
        classes=list(project.class_names),
        rows=project.grid_rows,
        cols=project.grid_cols,
        groups=project.class_groups,
        cover_classes=project.cover_classes,
        cover_bounds=project.cover_bounds,
    )


def model_version_name(version: ModelVersion) -> str:
    """How exports name a model version: its kind and id, e.g. ``seafeats-12``."""
    return f"{version.kind}-{version.id}"


def _prediction_rank(prediction: Prediction, shown_id: int | None) -> tuple[int, int]:
    return (int(prediction.model_version_id == shown_id), prediction.id)


def _flatten(probs: Sequence[Any], rows: int, cols: int) -> list[list[float]] | None:
    """probs[r][c][k] as a row-major list of cells, or None if the shape is off."""
    try:
        if len(probs) != rows or any(len(row) != cols for row in probs):
            return None
        return [[float(p) for p in cell] for row in probs for cell in row]
    except (TypeError, ValueError):
        return None


def _trained_on(session: Session, version: ModelVersion) -> frozenset[int]:
    """Ids of the images any of the version's models was trained on."""
    ids: set[int] = set()
    try:
        members = members_of(session, version)
    except ServingError:  # an ensemble with a deleted member: its own list is all we know
        members = [version]
    for member in members:
        ids.update(int(row[0]) for row in (member.training_set or {}).get("images", []))
    return frozenset(ids)


def iter_records(
    session: Session,
    project: ExportProject,
    shown: ModelVersion | None,
    *,
    batch_size: int = BATCH_SIZE,
) -> Iterator[ImageRecord]:
    """Every image of the project, in id order, with its labels and chosen prediction
    (``shown``'s where it has one)."""
    shown_id = shown.id if shown is not None else None
    versions = {
        v.id: v
        for v in session.scalars(select(ModelVersion).where(ModelVersion.project_id == project.id))
    }
    surveys = {
        s.id: s for s in session.scalars(select(Survey).where(Survey.project_id == project.id))
    }
    trained: dict[int, frozenset[int]] = {}
    last_id = 0
    while True:
        images = list(
            session.scalars(
                select(Image)
                .where(Image.project_id == project.id, Image.id > last_id)
                .order_by(Image.id)
                .limit(batch_size)
            )
        )
        if not images:
            return
        last_id = images[-1].id
        ids = [image.id for image in images]
        image_labels = {
            image_id: label
            for image_id, label in session.execute(
                select(ImageLabel.image_id, ImageLabel.label).where(ImageLabel.image_id.in_(ids))
            )
        }
        reviewed: dict[int, dict[tuple[int, int], ReviewedCell]] = {}
        for cell in session.scalars(select(PatchLabel).where(PatchLabel.image_id.in_(ids))):
            version = versions.get(cell.model_version_id) if cell.model_version_id else None
            reviewed.setdefault(cell.image_id, {})[(cell.row, cell.col)] = ReviewedCell(
                label=cell.label,
                source=cell.source,
                model_version=model_version_name(version) if version is not None else None,
            )
        chosen: dict[int, Prediction] = {}
        for prediction in session.scalars(
            select(Prediction).where(
                Prediction.image_id.in_(ids),
                Prediction.rows == project.rows,
                Prediction.cols == project.cols,
            )
        ):
            current = chosen.get(prediction.image_id)
            if current is None or _prediction_rank(prediction, shown_id) > _prediction_rank(
                current, shown_id
            ):
                chosen[prediction.image_id] = prediction
        for image in images:
            survey = surveys.get(image.survey_id) if image.survey_id is not None else None
            best = chosen.get(image.id)
            export_prediction = None
            if best is not None:
                flat = _flatten(best.probs, project.rows, project.cols)
                version = versions.get(best.model_version_id)
                if flat is not None:
                    if version is not None and version.id not in trained:
                        trained[version.id] = _trained_on(session, version)
                    export_prediction = ExportPrediction(
                        model_version=model_version_name(version)
                        if version is not None
                        else str(best.model_version_id),
                        probs=flat,
                        trained_on=version is not None and image.id in trained[version.id],
                    )
            yield ImageRecord(
                image=ExportImage(
                    id=image.id,
                    filename=image.original_filename,
                    width=image.width,
                    height=image.height,
                    site=image.site,
                    latitude=image.latitude,
                    longitude=image.longitude,
                    depth=image.depth,
                    taken_at=image.taken_at,
                    image_label=image_labels.get(image.id),
                    unmappable_reason=image.unmappable_reason,
                    survey=survey.name if survey is not None else None,
                    survey_date=survey.date if survey is not None else None,
                    transect=image.transect,
                ),
                reviewed=reviewed.get(image.id, {}),
                prediction=export_prediction,
            )
        # Drop the batch's ORM objects so a long export does not grow the identity map.
        session.expunge_all()
