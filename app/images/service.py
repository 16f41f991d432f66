"""Image queries (filters, keyset pages), detail, metadata edits and deletion."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

from fastapi import HTTPException
from sqlalchemy import Select, and_, exists, func, not_, select
from sqlalchemy.orm import Session

from app.auth.deps import ProjectAccess, check_project
from app.auth.models import Role, User
from app.images import surveys
from app.images.models import Image, Survey
from app.images.schemas import (
    ImageBulkUpdate,
    ImageDetail,
    ImagePage,
    ImageRead,
    ImageUpdate,
    ReviewState,
)
from app.labels.models import ImageLabel, PatchLabel
from app.labels.schemas import CellRead
from app.predictions.models import Prediction
from app.projects.models import Project
from app.retraining.service import held_out_set
from app.storage import Storage
from app.storage.derivatives import LONG_SIDE, derivative_key


def image_access(
    session: Session, user: User, image_id: int, minimum: Role
) -> tuple[Image, ProjectAccess]:
    """The image and the caller's project access; 404 unless the caller is a member."""
    image = session.get(Image, image_id)
    if image is None:
        raise HTTPException(404, f"image {image_id} not found")
    try:
        access = check_project(session, user, image.project_id, minimum)
    except HTTPException as exc:
        if exc.status_code == 404:
            raise HTTPException(404, f"image {image_id} not found") from None
        raise
    return image, access


# A part of the survey structure an image can lack, and the column that holds it.
MissingPart = Literal["site", "survey", "transect"]
_MISSING = {"site": Image.site, "survey": Image.survey_id, "transect": Image.transect}


@dataclass
class ImageFilters:
    label: int | None = None
    unlabelled: bool | None = None
    review: ReviewState | None = None
    site: str | None = None
    survey_id: int | None = None
    without: MissingPart | None = None
    filename: str | None = None
    has_prediction: bool | None = None
    uncertainty_min: float | None = None
    uncertainty_max: float | None = None


def _cells_count() -> Any:
    return (
        select(func.count(PatchLabel.id))
        .where(PatchLabel.image_id == Image.id)
        .correlate(Image)
        .scalar_subquery()
    )


def _escape_like(value: str) -> str:
    return value.replace("\\", "\\\\").replace("%", "\\%").replace("_", "\\_")


# The image columns a page lists (ImageRead's stored fields), read as plain rows: making
# an ORM object of each image took most of a listing's time.
_LISTED_COLUMNS = tuple(
    getattr(Image, name) for name in ImageRead.model_fields if name in Image.__table__.c
)


def _filtered(project: Project, filters: ImageFilters) -> Select[Any]:
    cells = _cells_count().label("cells_reviewed")
    query = (
        select(
            *_LISTED_COLUMNS, ImageLabel.label.label("label"), cells, Survey.name.label("survey")
        )
        .outerjoin(ImageLabel, ImageLabel.image_id == Image.id)
        .outerjoin(Survey, Survey.id == Image.survey_id)
        .where(Image.project_id == project.id)
    )
    # Every value is a bound parameter: nothing from the request is spliced into SQL.
    if filters.label is not None:
        query = query.where(ImageLabel.label == filters.label)
    if filters.unlabelled is True:
        query = query.where(ImageLabel.id.is_(None))
    elif filters.unlabelled is False:
        query = query.where(ImageLabel.id.is_not(None))
    if filters.site is not None:
        query = query.where(Image.site == filters.site)
    if filters.survey_id is not None:
        query = query.where(Image.survey_id == filters.survey_id)
    if filters.without is not None:
        query = query.where(_MISSING[filters.without].is_(None))
    if filters.filename:
        pattern = f"%{_escape_like(filters.filename)}%"
        query = query.where(Image.original_filename.like(pattern, escape="\\"))
    total = project.grid_rows * project.grid_cols
    if filters.review == "none":
        query = query.where(_cells_count() == 0)
    elif filters.review == "partly":
        query = query.where(_cells_count().between(1, total - 1))
    elif filters.review == "reviewed":
        query = query.where(_cells_count() >= total)
    if (
        filters.has_prediction is not None
        or filters.uncertainty_min is not None
        or filters.uncertainty_max is not None
    ):
        condition = Prediction.image_id == Image.id
        if filters.uncertainty_min is not None:
            condition = and_(condition, Prediction.uncertainty >= filters.uncertainty_min)
        if filters.uncertainty_max is not None:
            condition = and_(condition, Prediction.uncertainty <= filters.uncertainty_max)
        found = exists().where(condition)
        query = query.where(not_(found) if filters.has_prediction is False else found)
    return query


def review_state(cells: int, total: int) -> ReviewState:
    if cells <= 0:
        return "none"
    return "reviewed" if cells >= total else "partly"


def _review_fields(project: Project, label: int | None, cells: int) -> dict[str, Any]:
    """What ImageRead adds to an image's own columns."""
    return {
        "label": label,
        "label_name": (
            project.class_names[label]
            if label is not None and label < len(project.classes)
            else None
        ),
        "cells_reviewed": cells,
        "review_state": review_state(cells, project.grid_rows * project.grid_cols),
    }


def _read(project: Project, image: Image, label: int | None, cells: int) -> ImageRead:
    return ImageRead.model_validate(image).model_copy(update=_review_fields(project, label, cells))


def parse_cursor(cursor: str | None) -> int:
    if cursor is None or cursor == "":
        return 0
    if not (cursor.isascii() and cursor.isdigit()) or len(cursor) > 18:
        raise HTTPException(422, "cursor: not a cursor returned by this endpoint")
    return int(cursor)


def list_images(
    session: Session, project: Project, filters: ImageFilters, *, cursor: str | None, limit: int
) -> ImagePage:
    after = parse_cursor(cursor)
    query = _filtered(project, filters).where(Image.id > after).order_by(Image.id).limit(limit + 1)
    rows = session.execute(query).mappings().all()
    items = [
        ImageRead.model_validate(
            {**row, **_review_fields(project, row["label"], row["cells_reviewed"] or 0)}
        )
        for row in rows[:limit]
    ]
    next_cursor = str(items[-1].id) if len(rows) > limit and items else None
    return ImagePage(items=items, next_cursor=next_cursor)


def image_detail(session: Session, project: Project, image: Image) -> ImageDetail:
    label_row = session.scalar(select(ImageLabel).where(ImageLabel.image_id == image.id))
    cells = session.scalars(
        select(PatchLabel)
        .where(PatchLabel.image_id == image.id)
        .order_by(PatchLabel.row, PatchLabel.col)
    ).all()
    base = _read(project, image, label_row.label if label_row else None, len(cells))
    base.survey = surveys.survey_names(session, [image.survey_id]).get(image.survey_id or -1)
    return ImageDetail(
        **base.model_dump(),
        grid_rows=project.grid_rows,
        grid_cols=project.grid_cols,
        label_set_by=label_row.set_by if label_row else None,
        label_set_at=label_row.set_at if label_row else None,
        cells=[CellRead.model_validate(c) for c in cells],
        for_scoring=image.id in held_out_set(session, project.id),
    )


def _metadata_values(session: Session, project_id: int, body: ImageUpdate) -> dict[str, Any]:
    """The columns an edit sets: a survey named is looked up (or made), names are
    checked; 422 says what is wrong."""
    values = body.model_dump(exclude_unset=True, exclude={"image_ids"})
    try:
        for key in ("site", "transect"):
            if values.get(key) is not None:
                values[key] = surveys.clean_name(values[key], key)
        if values.get("site") is not None:
            surveys.check_site(values["site"], surveys.site_spellings(session, project_id))
        if "survey" in values:
            name = values.pop("survey")
            values["survey_id"] = (
                None
                if name is None
                else surveys.survey_named(
                    session, project_id, surveys.clean_name(name, "survey")
                ).id
            )
    except ValueError as exc:
        raise HTTPException(422, str(exc)) from None
    return values


def update_image(session: Session, image: Image, body: ImageUpdate) -> Image:
    for key, value in _metadata_values(session, image.project_id, body).items():
        setattr(image, key, value)
    session.flush()
    return image


def update_images(session: Session, project: Project, body: ImageBulkUpdate) -> int:
    """Set the given metadata fields on every listed image of the project (404 names
    the ids that are not in it)."""
    ids = list(dict.fromkeys(body.image_ids))
    images = session.scalars(
        select(Image).where(Image.project_id == project.id, Image.id.in_(ids))
    ).all()
    missing = sorted(set(ids) - {image.id for image in images})
    if missing:
        shown = ", ".join(str(i) for i in missing[:20])
        raise HTTPException(404, f"images not found in this project: {shown}")
    if not body.model_dump(exclude_unset=True, exclude={"image_ids"}):
        raise HTTPException(422, f"give at least one of {', '.join(ImageUpdate.model_fields)}")
    values = _metadata_values(session, project.id, body)
    for image in images:
        for key, value in values.items():
            setattr(image, key, value)
    session.flush()
    return len(images)


def _delete_files(session: Session, storage: Storage, keys: set[str]) -> None:
    """Delete stored files (and their derivatives) no image references any more."""
    for key in keys:
        if session.scalar(select(Image.id).where(Image.sha256 == key).limit(1)) is None:
            storage.delete(key)
            for kind in LONG_SIDE:
                storage.delete(derivative_key(key, kind))  # type: ignore[arg-type]


def delete_image(session: Session, storage: Storage, image: Image) -> None:
    key = image.sha256
    session.delete(image)
    session.commit()
    _delete_files(session, storage, {key})


def project_image_keys(session: Session, project: Project) -> set[str]:
    """Storage keys of the project's images (the rows go by ON DELETE CASCADE)."""
    return set(session.scalars(select(Image.sha256).where(Image.project_id == project.id)))


def delete_unreferenced_files(session: Session, storage: Storage, keys: set[str]) -> None:
    _delete_files(session, storage, keys)
