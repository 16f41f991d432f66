"""``POST /predict`` (one image, synchronous) and batch prediction jobs.

Limits, in order: authentication (401), the user's token bucket and concurrency caps
(429 with Retry-After), then the body (413/415/400), then models and grid (404/422).
"""

from __future__ import annotations

import json
from typing import Any

from fastapi import APIRouter, HTTPException, Path, Query, Request, Response
from fastapi.responses import JSONResponse
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool
from starlette.requests import ClientDisconnect

from app import multipart
from app.auth.deps import CurrentUser
from app.config import Settings
from app.deps import MAX_DB_ID, SessionDep, SettingsDep, StorageDep
from app.errors import ProblemError, problem_response, problem_responses
from app.imagebudget import (
    OVERLAY_BYTES_PER_PIXEL,
    PREDICT_BYTES_PER_PIXEL,
    BudgetBusy,
    declared_pixels,
)
from app.inference import service
from app.inference.schemas import BatchJob, BatchRequest, BatchResults, PredictResponse
from app.jobs.models import Job
from app.jobs.views import QueueDep
from app.ratelimit import Refused
from app.streaming import receive_upload

router = APIRouter(tags=["inference"], responses=problem_responses(401, 404, 422, 429))

UNLIMITED_BODY = 2**62
MAX_ID = MAX_DB_ID  # 32-bit id columns
_PREDICT_BODY: dict[str, Any] = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["file"],
                    "properties": {
                        "file": {"type": "string", "format": "binary"},
                        "project_id": {"type": "integer"},
                        "model_version_id": {"type": "integer"},
                        "rows": {"type": "integer"},
                        "cols": {"type": "integer"},
                        "overlay": {"type": "boolean"},
                    },
                }
            },
            "image/jpeg": {"schema": {"type": "string", "format": "binary"}},
            "image/png": {"schema": {"type": "string", "format": "binary"}},
        },
    }
}
_BATCH_BODY: dict[str, Any] = {
    "requestBody": {
        "required": True,
        "content": {
            "application/json": {"schema": BatchRequest.model_json_schema()},
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "properties": {
                        "files": {"type": "array", "items": {"type": "string", "format": "binary"}}
                    },
                }
            },
        },
    }
}


def _too_many(request: Request, exc: Refused) -> JSONResponse:
    return problem_response(request, 429, exc.detail, headers={"Retry-After": str(exc.retry_after)})


def _wants_png(request: Request) -> bool:
    accept = request.headers.get("accept", "").lower()
    return "image/png" in accept and "application/json" not in accept


@router.post(
    "/predict",
    response_model=PredictResponse,
    openapi_extra=_PREDICT_BODY,
    responses={
        **problem_responses(400, 409, 413, 415),
        200: {"content": {"image/png": {}}, "description": "Prediction (or overlay PNG)"},
    },
    summary="Predict the patch grid of one image synchronously",
    # The body limit is SEAGRASS_PREDICT_MAX_BYTES, enforced while reading.
    max_body_size=UNLIMITED_BODY,
)
async def predict(
    request: Request,
    user: CurrentUser,
    session: SessionDep,
    settings: SettingsDep,
    project_id: int | None = Query(None, ge=1, le=MAX_ID),
    model_version_id: int | None = Query(None, ge=1, le=MAX_ID),
    rows: int | None = Query(None, ge=1, le=10_000),
    cols: int | None = Query(None, ge=1, le=10_000),
    overlay: bool = Query(False, description="also render the overlay PNG (base64 in JSON)"),
) -> Response:
    """One image as multipart field ``file`` (or a raw ``image/*`` body). Without
    ``model_version_id`` the project's active models answer (SeaFeats and SeaCLIP
    ensembled when both are active). ``Accept: image/png`` returns the overlay PNG."""
    state = service.get_state(request.app)
    key = service.caller_key(user)
    try:
        state.rate.take(key)
        state.concurrency.acquire(key)
    except Refused as exc:
        return _too_many(request, exc)
    try:
        body = await service.read_predict_body(
            request.stream(),
            request.headers.get("content-type", ""),
            request.headers.get("content-length"),
            state.settings.predict_max_bytes,
        )
        fields = body.fields
        project_id = (
            service.parse_int("project_id", fields.get("project_id"), 1, MAX_ID) or project_id
        )
        model_version_id = (
            service.parse_int("model_version_id", fields.get("model_version_id"), 1, MAX_ID)
            or model_version_id
        )
        rows = service.parse_int("rows", fields.get("rows"), 1, 10_000) or rows
        cols = service.parse_int("cols", fields.get("cols"), 1, 10_000) or cols
        if "overlay" in fields:
            overlay = service.parse_bool("overlay", fields["overlay"])
        png = _wants_png(request)
        data = service.check_image_bytes(body.data, settings.max_image_pixels)

        def resolve() -> tuple[Any, ...]:
            models = service.resolve_models(session, user, project_id, model_version_id)
            grid = service.check_grid(rows, cols, models.project, state.settings.predict_max_grid)
            described = models.describe()
            # Everything the answer needs is loaded: give the connection back before
            # waiting for image memory and running the models.
            session.close()
            return models.refs, grid, models, described

        refs, (grid_rows, grid_cols), models, described = await run_in_threadpool(resolve)
        per_pixel = PREDICT_BYTES_PER_PIXEL + (OVERLAY_BYTES_PER_PIXEL if overlay or png else 0)
        pixels = declared_pixels(data, fallback=settings.max_image_pixels)
        async with request.app.state.image_budget.hold_async(pixels * per_pixel):
            outcome = await service.run_inference(
                state, refs, grid_rows, grid_cols, data, body.filename, overlay or png
            )
    except BudgetBusy as exc:
        raise HTTPException(503, exc.detail, {"Retry-After": str(exc.retry_after)}) from None
    except ClientDisconnect:
        raise ProblemError(400, "client disconnected during upload") from None
    finally:
        state.concurrency.release(key)
    used = ",".join(str(v["id"]) for v in described)
    if png and outcome.overlay_png is not None:
        return Response(
            outcome.overlay_png, media_type="image/png", headers={"X-Model-Versions": used}
        )
    return JSONResponse(service.response_body(outcome, models.project.id, described, overlay))


# ------------------------------------------------------------------ batch


def _job_out(job: Job, ttl_s: int) -> BatchJob:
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
        results_expire_at=service.expires_at(job, ttl_s),
        results_url=f"/api/v1/predict/jobs/{job.id}/results",
    )


@router.post(
    "/predict/jobs",
    status_code=202,
    openapi_extra=_BATCH_BODY,
    responses=problem_responses(400, 403, 409, 413, 415, 503),
    summary="Predict many images in the background (stored image ids or uploaded files)",
    max_body_size=UNLIMITED_BODY,
)
async def submit_batch(
    request: Request,
    user: CurrentUser,
    session: SessionDep,
    settings: SettingsDep,
    storage: StorageDep,
    queue: QueueDep,
    project_id: int | None = Query(None, ge=1, le=MAX_ID, description="for multipart uploads"),
    model_version_id: int | None = Query(None, ge=1, le=MAX_ID),
) -> BatchJob:
    """JSON ``{"project_id", "image_ids", "model_version_id"?}`` predicts stored images;
    multipart ``files`` (with ``?project_id=``) stores them in the project first (the
    annotator role is needed) and predicts them. Poll ``GET /predict/jobs/{id}``."""
    state = service.get_state(request.app)
    media, options = multipart.media_type(request.headers.get("content-type"))
    uploads: list[dict[str, Any]] | None = None
    if media == "application/json":
        raw = await service.read_limited(request.stream(), settings.max_body_bytes)
        try:
            parsed = BatchRequest.model_validate(json.loads(raw or b"null"))
        except (ValueError, ValidationError) as exc:
            detail = exc.errors()[0]["msg"] if isinstance(exc, ValidationError) else "invalid JSON"
            where = (
                ".".join(str(p) for p in exc.errors()[0]["loc"])
                if isinstance(exc, ValidationError)
                else ""
            )
            raise ProblemError(422, f"{where}: {detail}" if where else detail) from None
        if len(parsed.image_ids) > state.settings.predict_batch_max_images:
            raise ProblemError(
                413, f"at most {state.settings.predict_batch_max_images} images per batch job"
            )
        if project_id is not None and project_id != parsed.project_id:
            raise ProblemError(422, "project_id in the query and the body differ")
        project_id = parsed.project_id
        model_version_id = parsed.model_version_id or model_version_id

        def prepare_ids() -> Job:
            project = service.member_project(session, user, parsed.project_id)
            if not service.can_write(session, user, project.id):
                raise ProblemError(403, "batch prediction needs the annotator role")
            ids = service.check_image_ids(session, project, parsed.image_ids)
            version = service.batch_version(session, project.id, model_version_id, user)
            return service.submit_batch(session, queue, project, user, ids, version)

        job = await run_in_threadpool(prepare_ids)
        return _job_out(job, state.settings.predict_results_ttl_s)
    if media != multipart.MULTIPART:
        raise ProblemError(
            415, "send JSON {project_id, image_ids} or multipart/form-data files (field 'files')"
        )
    if project_id is None:
        raise ProblemError(422, "project_id: a query parameter is required with uploaded files")
    boundary = multipart.upload_boundary(
        options, request.headers.get("content-length"), settings.max_request_bytes
    )

    def check_project() -> Any:
        project = service.member_project(session, user, project_id)
        if not service.can_write(session, user, project.id):
            raise ProblemError(403, "uploading images needs the annotator role")
        # Fails before any file is stored when there is nothing to predict with.
        service.batch_version(session, project.id, model_version_id, user)
        return project

    project = await run_in_threadpool(check_project)
    result = await receive_upload(
        request,
        session=session,
        storage=storage,
        settings=settings,
        project=project,
        user=user,
        boundary=boundary,
    )
    uploads = [o.model_dump(mode="json") for o in result.files]
    ids = [o.image_id for o in result.files if o.image_id is not None]
    if not ids:
        raise ProblemError(422, "no usable image in the upload", files=uploads)
    if len(ids) > state.settings.predict_batch_max_images:
        raise ProblemError(
            413, f"at most {state.settings.predict_batch_max_images} images per batch job"
        )

    def submit() -> Job:
        version = service.batch_version(session, project.id, model_version_id, user)
        return service.submit_batch(session, queue, project, user, ids, version, uploads)

    job = await run_in_threadpool(submit)
    return _job_out(job, state.settings.predict_results_ttl_s)


@router.get("/predict/jobs/{job_id}")
def batch_status(
    request: Request,
    user: CurrentUser,
    session: SessionDep,
    job_id: int = Path(ge=1, le=MAX_ID),
) -> BatchJob:
    ttl = _ttl(request)
    return _job_out(service.get_batch_job(session, user, job_id), ttl)


@router.get("/predict/jobs/{job_id}/results", responses=problem_responses(409, 410))
def batch_results(
    request: Request,
    user: CurrentUser,
    session: SessionDep,
    job_id: int = Path(ge=1, le=MAX_ID),
) -> BatchResults:
    """The prediction JSON of every image once the job succeeded (409 before; 410 after
    SEAGRASS_PREDICT_RESULTS_TTL_S)."""
    job = service.get_batch_job(session, user, job_id)
    return BatchResults.model_validate(service.batch_results(session, job, _ttl(request)))


def _ttl(request: Request) -> int:
    settings: Settings = request.app.state.settings
    return settings.predict_results_ttl_s
