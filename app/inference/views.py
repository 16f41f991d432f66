"""``POST /predict`` (one image, synchronous) and batch prediction jobs.

Limits, in order: authentication (401), the user's token bucket and concurrency caps
(429 with Retry-After), then the body (413/415/400), then models and grid (404/422).
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, HTTPException, Path, Query, Request, Response
from fastapi.responses import JSONResponse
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
from app.inference import batch, choice, running
from app.inference.body import (
    MAX_GRID_SIDE,
    PredictParams,
    check_image_bytes,
    read_limited,
    read_predict_body,
)
from app.inference.schemas import BatchJob, BatchRequest, BatchResults, PredictResponse
from app.inference.state import caller_key, get_state
from app.jobs.models import Job
from app.jobs.views import QueueDep
from app.projects.models import Project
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
    rows: int | None = Query(None, ge=1, le=MAX_GRID_SIDE),
    cols: int | None = Query(None, ge=1, le=MAX_GRID_SIDE),
    overlay: bool = Query(False, description="also render the overlay PNG (base64 in JSON)"),
) -> Response:
    """One image as multipart field ``file`` (or a raw ``image/*`` body). Without
    ``model_version_id`` the project's active models answer (SeaFeats and SeaCLIP
    ensembled when both are active). ``Accept: image/png`` returns the overlay PNG."""
    state = get_state(request.app)
    key = caller_key(user)
    try:
        state.rate.take(key)
        release = state.concurrency.acquire(key)
    except Refused as exc:
        return _too_many(request, exc)
    try:
        body = await read_predict_body(
            request.stream(),
            request.headers.get("content-type", ""),
            request.headers.get("content-length"),
            state.settings.predict_max_bytes,
        )
        params = PredictParams(project_id, model_version_id, rows, cols, overlay)
        params = params.with_fields(body.fields)
        png = _wants_png(request)
        data = check_image_bytes(body.data, settings.max_image_pixels)

        def choose() -> choice.Choice:
            chosen = choice.choose(session, user, params, state.settings.predict_max_grid)
            # Everything the answer needs is loaded: give the connection back before
            # waiting for image memory and running the models.
            session.close()
            return chosen

        chosen = await run_in_threadpool(choose)
        with_overlay = params.overlay or png
        per_pixel = PREDICT_BYTES_PER_PIXEL + (OVERLAY_BYTES_PER_PIXEL if with_overlay else 0)
        pixels = declared_pixels(data, fallback=settings.max_image_pixels)
        async with request.app.state.image_budget.hold_async(pixels * per_pixel):
            outcome = await running.run_inference(state, chosen, data, body.filename, with_overlay)
    except BudgetBusy as exc:
        raise HTTPException(503, exc.detail, {"Retry-After": str(exc.retry_after)}) from None
    except ClientDisconnect:
        raise ProblemError(400, "client disconnected during upload") from None
    finally:
        release()
    if png and outcome.overlay_png is not None:
        return Response(
            outcome.overlay_png,
            media_type="image/png",
            headers={"X-Model-Versions": chosen.version_ids},
        )
    return JSONResponse(
        running.response_body(outcome, chosen.project_id, chosen.described, params.overlay)
    )


# ------------------------------------------------------------------ batch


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
    state = get_state(request.app)
    max_images = state.settings.predict_batch_max_images
    ttl = state.settings.predict_results_ttl_s
    media, options = multipart.media_type(request.headers.get("content-type"))
    if media == "application/json":
        raw = await read_limited(request.stream(), settings.max_body_bytes)
        parsed = batch.parse_request(raw, max_images)
        if project_id is not None and project_id != parsed.project_id:
            raise ProblemError(422, "project_id in the query and the body differ")
        version_id = parsed.model_version_id or model_version_id
        job = await run_in_threadpool(batch.submit_stored, session, queue, user, parsed, version_id)
        return batch.job_out(job, ttl)
    if media != multipart.MULTIPART:
        raise ProblemError(
            415, "send JSON {project_id, image_ids} or multipart/form-data files (field 'files')"
        )
    if project_id is None:
        raise ProblemError(422, "project_id: a query parameter is required with uploaded files")
    boundary = multipart.upload_boundary(
        options, request.headers.get("content-length"), settings.max_request_bytes
    )

    def check_project() -> Project:
        project = batch.writable_project(session, user, project_id, "uploading images")
        # Fails before any file is stored when there is nothing to predict with.
        batch.batch_version(session, project.id, model_version_id, user)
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
    batch.check_batch_size(len(ids), max_images)

    def submit() -> Job:
        version = batch.batch_version(session, project.id, model_version_id, user)
        return batch.submit_batch(session, queue, project, user, ids, version, uploads)

    job = await run_in_threadpool(submit)
    return batch.job_out(job, ttl)


@router.get("/predict/jobs/{job_id}")
def batch_status(
    request: Request,
    user: CurrentUser,
    session: SessionDep,
    job_id: int = Path(ge=1, le=MAX_ID),
) -> BatchJob:
    ttl = _ttl(request)
    return batch.job_out(batch.get_batch_job(session, user, job_id), ttl)


@router.get("/predict/jobs/{job_id}/results", responses=problem_responses(409, 410))
def batch_results(
    request: Request,
    user: CurrentUser,
    session: SessionDep,
    job_id: int = Path(ge=1, le=MAX_ID),
) -> BatchResults:
    """The prediction JSON of every image once the job succeeded (409 before; 410 after
    SEAGRASS_PREDICT_RESULTS_TTL_S)."""
    job = batch.get_batch_job(session, user, job_id)
    return BatchResults.model_validate(batch.batch_results(session, job, _ttl(request)))


def _ttl(request: Request) -> int:
    settings: Settings = request.app.state.settings
    return settings.predict_results_ttl_s
