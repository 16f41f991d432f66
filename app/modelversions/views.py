"""Model registry API: list, get, promote, roll back, build an ensemble, delete."""

from __future__ import annotations

from fastapi import APIRouter, Query, Response
from fastapi.responses import FileResponse, StreamingResponse

from app.auth.deps import AdminAccess, ViewerAccess
from app.deps import DbId, SessionDep, SettingsDep, StorageDep
from app.errors import ProblemError, problem_responses
from app.flows import promotion
from app.images.ranges import object_chunks
from app.modelversions import onnx, service
from app.modelversions.models import ModelKind, ModelStatus
from app.modelversions.schemas import (
    EnsembleRequest,
    ModelVersionDetail,
    ModelVersionOut,
    RollbackRequest,
)

router = APIRouter(prefix="/projects/{project_id}/models", tags=["models"])


def _problem(exc: service.RegistryError) -> ProblemError:
    return ProblemError(exc.status, exc.detail)


@router.get("")
def list_versions(
    access: ViewerAccess,
    session: SessionDep,
    kind: ModelKind | None = Query(default=None),
    status: ModelStatus | None = Query(default=None),
) -> list[ModelVersionOut]:
    versions = service.list_versions(
        session,
        access.project.id,
        kind.value if kind else None,
        status.value if status else None,
    )
    return [ModelVersionOut.model_validate(v) for v in versions]


@router.get("/{version_id}", responses=problem_responses(404))
def get_version(version_id: DbId, access: ViewerAccess, session: SessionDep) -> ModelVersionDetail:
    try:
        return ModelVersionDetail.model_validate(
            service.get_version(session, access.project.id, version_id)
        )
    except service.RegistryError as exc:
        raise _problem(exc) from None


@router.get(
    "/{version_id}/onnx",
    response_class=Response,
    responses={
        200: {"content": {"application/octet-stream": {}}, "description": "The ONNX file"},
        **problem_responses(404, 409, 503),
    },
)
def download_onnx(
    version_id: DbId, access: ViewerAccess, session: SessionDep, store: StorageDep
) -> Response:
    """The version's model as an ONNX file (grid, input size, normalisation and classes
    in its metadata) for onnxruntime without torch; built on the first download."""
    try:
        source = onnx.onnx_source(service.get_version(session, access.project.id, version_id))
        project_id = access.project.id
        session.close()  # no database connection held while the export runs
        key = onnx.onnx_file(store, source)
    except service.RegistryError as exc:
        raise _problem(exc) from None
    filename = f"project-{project_id}-{source.kind}-{source.version_id}.onnx"
    headers = {"Content-Disposition": f'attachment; filename="{filename}"'}
    path = store.local_path(key)
    if path is not None:
        return FileResponse(path, media_type="application/octet-stream", headers=headers)
    size = store.size(key)
    return StreamingResponse(
        object_chunks(store, key, 0, size),
        media_type="application/octet-stream",
        headers={**headers, "Content-Length": str(size)},
    )


@router.post("/{version_id}/promote", responses=problem_responses(404))
def promote(
    version_id: DbId, access: AdminAccess, session: SessionDep, settings: SettingsDep
) -> ModelVersionOut:
    """Make this version the project's active model of its kind (the previous is retired)
    and refresh the stored predictions to what serves now."""
    try:
        version = service.get_version(session, access.project.id, version_id)
        return ModelVersionOut.model_validate(
            promotion.promote(session, version, access.user.id, settings)
        )
    except service.RegistryError as exc:
        raise _problem(exc) from None


@router.post("/rollback", responses=problem_responses(409))
def rollback(
    body: RollbackRequest, access: AdminAccess, session: SessionDep, settings: SettingsDep
) -> ModelVersionOut:
    """Retire the active version of ``kind`` and reactivate the one promoted before it."""
    try:
        version = promotion.rollback(
            session, access.project.id, body.kind.value, access.user.id, settings
        )
        return ModelVersionOut.model_validate(version)
    except service.RegistryError as exc:
        raise _problem(exc) from None


@router.post("/ensemble", status_code=201, responses=problem_responses(404, 422))
def create_ensemble(
    body: EnsembleRequest,
    access: AdminAccess,
    session: SessionDep,
    settings: SettingsDep,
) -> ModelVersionOut:
    """A candidate ensemble of existing versions (standardised logits averaged)."""
    try:
        version = promotion.create_ensemble(
            session, access.project.id, body.component_ids, access.user.id, settings
        )
        return ModelVersionOut.model_validate(version)
    except service.RegistryError as exc:
        raise _problem(exc) from None


@router.delete("/{version_id}", status_code=204, responses=problem_responses(404, 409))
def delete_version(
    version_id: DbId,
    access: AdminAccess,
    session: SessionDep,
    store: StorageDep,
) -> Response:
    """Delete a non-active version and its predictions; its file stays while another
    version still uses it."""
    try:
        version = service.get_version(session, access.project.id, version_id)
        service.delete_version(session, store, version)
    except service.RegistryError as exc:
        raise _problem(exc) from None
    return Response(status_code=204)
