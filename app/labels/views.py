"""Label endpoints: an image's label (single and bulk), its cells, and its history."""

from __future__ import annotations

import logging

from fastapi import APIRouter, Query, Response

from app.auth.deps import AnnotatorAccess, CurrentUser
from app.auth.models import Role
from app.deps import MAX_DB_ID, DbId, SessionDep, SettingsDep
from app.errors import problem_responses
from app.flows.retrain_status import RetrainStatus, retrain_status
from app.flows.retrain_trigger import on_labels_changed
from app.images.service import image_access
from app.labels import service
from app.labels.schemas import (
    BulkImageLabels,
    BulkImageLabelsResult,
    CellsState,
    CellsWrite,
    CellsWritten,
    ImageLabelRead,
    ImageLabelWrite,
    LabelEventRead,
)


class CellsSaved(CellsWritten):
    """A write's state, and where the project's retraining stands after it (null when
    that could not be read: the save itself succeeded)."""

    retraining: RetrainStatus | None = None


log = logging.getLogger(__name__)
router = APIRouter(tags=["labels"], responses=problem_responses(401, 403, 404, 422))


@router.get("/images/{image_id}/label")
def get_label(image_id: DbId, user: CurrentUser, session: SessionDep) -> ImageLabelRead:
    image, access = image_access(session, user, image_id, Role.viewer)
    return service.get_image_label(session, access.project, image)


@router.put("/images/{image_id}/label")
def set_label(
    image_id: DbId,
    body: ImageLabelWrite,
    user: CurrentUser,
    session: SessionDep,
    settings: SettingsDep,
) -> ImageLabelRead:
    image, access = image_access(session, user, image_id, Role.annotator)
    out = service.set_image_label(session, access.project, image, body.label, user)
    session.commit()
    on_labels_changed(session, access.project, settings, user.id)
    return out


@router.delete("/images/{image_id}/label", status_code=204, response_class=Response)
def clear_label(
    image_id: DbId, user: CurrentUser, session: SessionDep, settings: SettingsDep
) -> Response:
    image, access = image_access(session, user, image_id, Role.annotator)
    service.set_image_label(session, access.project, image, None, user)
    session.commit()
    on_labels_changed(session, access.project, settings, user.id)
    return Response(status_code=204)


@router.post("/projects/{project_id}/image-labels")
def bulk_labels(
    body: BulkImageLabels,
    access: AnnotatorAccess,
    session: SessionDep,
    settings: SettingsDep,
) -> BulkImageLabelsResult:
    out = service.bulk_image_labels(
        session, access.project, body.items, access.user, only_unlabelled=body.only_unlabelled
    )
    session.commit()
    on_labels_changed(session, access.project, settings, access.user.id)
    return out


@router.get("/images/{image_id}/cells")
def get_cells(image_id: DbId, user: CurrentUser, session: SessionDep) -> CellsState:
    image, access = image_access(session, user, image_id, Role.viewer)
    return service.cells_state(session, access.project, image.id)


@router.put(
    "/images/{image_id}/cells",
    responses=problem_responses(409),
    summary="Set cells; refused with 409 and the current state when base_version is stale",
)
def put_cells(
    image_id: DbId,
    body: CellsWrite,
    user: CurrentUser,
    session: SessionDep,
    settings: SettingsDep,
) -> CellsSaved:
    image, access = image_access(session, user, image_id, Role.annotator)
    out = service.write_cells(session, access.project, image, body, user)
    started = on_labels_changed(session, access.project, settings, user.id)
    try:
        status = retrain_status(session, access.project)
    except Exception:
        session.rollback()
        log.exception("retraining status after a save in project %s", access.project.id)
        status = None
    return CellsSaved(**out.model_dump(), trainings_started=started, retraining=status)


@router.get("/images/{image_id}/history")
def get_history(
    image_id: DbId,
    user: CurrentUser,
    session: SessionDep,
    limit: int = Query(200, ge=1, le=1000),
    before: int | None = Query(
        None, ge=1, le=MAX_DB_ID, description="only events with a smaller id"
    ),
) -> list[LabelEventRead]:
    image, _ = image_access(session, user, image_id, Role.viewer)
    events = service.history(session, image.id, limit=limit, before=before)
    return [LabelEventRead.model_validate(e) for e in events]
