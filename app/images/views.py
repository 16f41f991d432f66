"""Image endpoints: streamed multipart upload, filtered keyset listing, detail,
metadata edit, delete, and the file / thumbnail / display-size downloads."""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator
from typing import Any, Literal
from urllib.parse import quote

import anyio
import anyio.to_thread
from fastapi import APIRouter, HTTPException, Query, Request, Response
from fastapi.responses import FileResponse, StreamingResponse
from sqlalchemy.orm import Session

from app import multipart
from app.auth.deps import AnnotatorAccess, CurrentUser, ProjectAccess, ViewerAccess
from app.auth.models import Role, User
from app.deps import MAX_DB_ID, DbId, SessionDep, SettingsDep, StorageDep
from app.errors import problem_responses
from app.flows.predicting import on_images_uploaded
from app.imagebudget import (
    DECODE_BYTES_PER_PIXEL,
    BudgetBusy,
    ImageMemoryBudget,
    run_at_low_priority,
)
from app.images import service
from app.images.metadata import METADATA_COLUMNS
from app.images.ranges import RangeNotSatisfiable, byte_range, object_chunks
from app.images.region import MAX_REGION_SIDE, check_region, render_region
from app.images.schemas import (
    ImageBulkUpdate,
    ImageBulkUpdated,
    ImageDetail,
    ImagePage,
    ImageRead,
    ImageUpdate,
    ReviewState,
    UploadResult,
)
from app.labels.service import resolve_label
from app.storage import ObjectNotFound, Storage
from app.storage.derivatives import derivative_key, get_derivative
from app.streaming import receive_upload
from ml.errors import ImageError

log = logging.getLogger(__name__)
router = APIRouter(tags=["images"], responses=problem_responses(401, 403, 404, 422))

UNLIMITED_BODY = 2**62
_UPLOAD_BODY: dict[str, Any] = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "properties": {
                        "files": {
                            "type": "array",
                            "items": {"type": "string", "format": "binary"},
                            "description": "Image files; each is answered separately.",
                        },
                        "metadata": {
                            "type": "string",
                            "format": "binary",
                            "description": f"Optional CSV: {', '.join(METADATA_COLUMNS)} "
                            "(taken_at in ISO 8601), matched by filename.",
                        },
                    },
                }
            }
        },
    }
}


@router.post(
    "/projects/{project_id}/images",
    openapi_extra=_UPLOAD_BODY,
    responses=problem_responses(400, 408, 413, 415, 429, 503),
    summary="Upload many images (and an optional metadata CSV) in one multipart request",
    # The app-wide JSON body limit does not apply: the upload enforces its own limits
    # (SEAGRASS_MAX_UPLOAD_BYTES per file, SEAGRASS_MAX_REQUEST_BYTES per request), its
    # pace and the uploads in progress per user (see app.streaming).
    max_body_size=UNLIMITED_BODY,
)
async def upload_images(
    request: Request,
    access: AnnotatorAccess,
    session: SessionDep,
    storage: StorageDep,
    settings: SettingsDep,
) -> UploadResult:
    media, options = multipart.media_type(request.headers.get("content-type"))
    if media != multipart.MULTIPART:
        raise HTTPException(415, "send the images as multipart/form-data (field 'files')")
    boundary = multipart.upload_boundary(
        options, request.headers.get("content-length"), settings.max_request_bytes
    )
    result = await receive_upload(
        request,
        session=session,
        storage=storage,
        settings=settings,
        project=access.project,
        user=access.user,
        boundary=boundary,
    )
    # New images are predicted in the background by what serves the project.
    stored = [f.image_id for f in result.files if f.status == "stored" and f.image_id]
    await anyio.to_thread.run_sync(
        on_images_uploaded, session, access.project.id, stored, access.user.id, settings
    )
    return result


def label_filter(access: ProjectAccess, label: str | None) -> int | None:
    return resolve_label(access.project, label) if label is not None else None


@router.get("/projects/{project_id}/images")
def list_images(
    access: ViewerAccess,
    session: SessionDep,
    label: str | None = Query(None, max_length=100, description="class index or name"),
    unlabelled: bool | None = Query(
        None, description="only images without (true) / with (false) an image label"
    ),
    review: ReviewState | None = Query(None, description="patch review state"),
    site: str | None = Query(None, max_length=200),
    survey_id: int | None = Query(None, ge=0, le=MAX_DB_ID, description="only this survey's"),
    without: service.MissingPart | None = Query(
        None, description="only images with no site, no survey or no transect"
    ),
    filename: str | None = Query(None, max_length=255, description="substring of the file name"),
    has_prediction: bool | None = None,
    uncertainty_min: float | None = Query(None, ge=0, le=1),
    uncertainty_max: float | None = Query(None, ge=0, le=1),
    cursor: str | None = Query(None, max_length=32, description="next_cursor of the previous page"),
    limit: int = Query(100, ge=1, le=500),
) -> ImagePage:
    filters = service.ImageFilters(
        label=label_filter(access, label),
        unlabelled=unlabelled,
        review=review,
        site=site,
        survey_id=survey_id,
        without=without,
        filename=filename,
        has_prediction=has_prediction,
        uncertainty_min=uncertainty_min,
        uncertainty_max=uncertainty_max,
    )
    return service.list_images(session, access.project, filters, cursor=cursor, limit=limit)


@router.patch(
    "/projects/{project_id}/images",
    summary="Set the metadata of many images at once (the columns of a metadata CSV)",
)
def update_images(
    body: ImageBulkUpdate, access: AnnotatorAccess, session: SessionDep
) -> ImageBulkUpdated:
    updated = service.update_images(session, access.project, body)
    session.commit()
    return ImageBulkUpdated(updated=updated)


@router.get("/images/{image_id}")
def get_image(image_id: DbId, user: CurrentUser, session: SessionDep) -> ImageDetail:
    image, access = service.image_access(session, user, image_id, Role.viewer)
    return service.image_detail(session, access.project, image)


@router.patch("/images/{image_id}")
def update_image(
    image_id: DbId,
    body: ImageUpdate,
    user: CurrentUser,
    session: SessionDep,
) -> ImageDetail:
    image, access = service.image_access(session, user, image_id, Role.annotator)
    service.update_image(session, image, body)
    session.commit()
    return service.image_detail(session, access.project, image)


@router.delete("/images/{image_id}", status_code=204, response_class=Response)
def delete_image(
    image_id: DbId,
    user: CurrentUser,
    session: SessionDep,
    storage: StorageDep,
) -> Response:
    """Delete an image with its labels and predictions, for good: project admins only
    (an annotator's mistake must not cost the project its work)."""
    image, _ = service.image_access(session, user, image_id, Role.admin)
    service.delete_image(session, storage, image)
    return Response(status_code=204)


_CACHE = "private, max-age=31536000, immutable"


def _serve(
    request: Request, storage: Storage, key: str, media_type: str, filename: str
) -> Response:
    etag = f'"{key}"'
    headers = {
        "ETag": etag,
        "Cache-Control": _CACHE,
        "Content-Disposition": f"inline; filename*=UTF-8''{quote(filename)}",
        "X-Content-Type-Options": "nosniff",
    }
    if etag in [t.strip() for t in request.headers.get("if-none-match", "").split(",")]:
        return Response(status_code=304, headers=headers)
    path = storage.local_path(key)
    if path is not None:
        return FileResponse(path, media_type=media_type, headers=headers)
    try:
        size = storage.size(key)
        span = byte_range(request.headers.get("range"), size)
    except ObjectNotFound:
        raise HTTPException(404, "the image's file is missing from storage") from None
    except RangeNotSatisfiable:
        return Response(status_code=416, headers={**headers, "Content-Range": f"bytes */{size}"})
    start, end = span or (0, size)
    headers.update({"Accept-Ranges": "bytes", "Content-Length": str(end - start)})
    if span is not None:
        headers["Content-Range"] = f"bytes {start}-{end - 1}/{size}"
    return StreamingResponse(
        object_chunks(storage, key, start, end),
        status_code=206 if span is not None else 200,
        media_type=media_type,
        headers=headers,
    )


_BINARY: dict[int | str, dict[str, Any]] = {
    200: {"content": {"image/*": {}}, "description": "The image bytes"},
    304: {"description": "Not modified"},
}


@router.get("/images/{image_id}/file", response_class=Response, responses=_BINARY)
def image_file(
    image_id: DbId,
    request: Request,
    user: CurrentUser,
    session: SessionDep,
    storage: StorageDep,
) -> Response:
    image, _ = service.image_access(session, user, image_id, Role.viewer)
    return _serve(request, storage, image.sha256, image.mime, image.original_filename)


@contextlib.contextmanager
def _decode_errors(image_id: int) -> Iterator[None]:
    """What decoding a stored photo may raise, as the answers it means. A decoder's
    message names the stored file's path: it goes to the log, never to the client."""
    try:
        yield
    except BudgetBusy as exc:
        raise HTTPException(503, exc.detail, {"Retry-After": str(exc.retry_after)}) from None
    except ObjectNotFound:
        raise HTTPException(404, "the image's file is missing from storage") from None
    except ImageError as exc:
        log.warning("stored image cannot be decoded", extra={"image_id": image_id, "why": str(exc)})
        raise HTTPException(
            422,
            f"image {image_id}'s stored file cannot be decoded (corrupt, truncated or not "
            "an image); delete the image and upload the original again",
        ) from None


def _derivative(
    image_id: DbId,
    kind: Literal["thumb", "display"],
    request: Request,
    user: User,
    session: Session,
    storage: Storage,
) -> Response:
    image, _ = service.image_access(session, user, image_id, Role.viewer)
    # Making a derivative decodes the whole photo and may wait for image memory:
    # give the database connection back first.
    session.close()
    budget: ImageMemoryBudget = request.app.state.image_budget
    with _decode_errors(image_id):
        key = derivative_key(image.sha256, kind)
        if not storage.exists(key):
            with budget.hold(image.width * image.height * DECODE_BYTES_PER_PIXEL):
                key = run_at_low_priority(get_derivative, storage, image.sha256, kind)
    stem = image.original_filename.rsplit(".", 1)[0]
    return _serve(request, storage, key, "image/jpeg", f"{stem}-{kind}.jpg")


@router.get("/images/{image_id}/thumbnail", response_class=Response, responses=_BINARY)
def image_thumbnail(
    image_id: DbId,
    request: Request,
    user: CurrentUser,
    session: SessionDep,
    storage: StorageDep,
) -> Response:
    return _derivative(image_id, "thumb", request, user, session, storage)


@router.get("/images/{image_id}/display", response_class=Response, responses=_BINARY)
def image_display(
    image_id: DbId,
    request: Request,
    user: CurrentUser,
    session: SessionDep,
    storage: StorageDep,
) -> Response:
    return _derivative(image_id, "display", request, user, session, storage)


@router.get(
    "/images/{image_id}/region",
    response_class=Response,
    responses={200: {"content": {"image/jpeg": {}}, "description": "The crop as JPEG"}},
    summary="A box of the original photo, scaled down to a width (for zooming)",
)
def image_region(
    image_id: DbId,
    request: Request,
    user: CurrentUser,
    session: SessionDep,
    storage: StorageDep,
    x: int = Query(ge=0, le=MAX_DB_ID, description="left edge, photo pixels"),
    y: int = Query(ge=0, le=MAX_DB_ID, description="top edge, photo pixels"),
    w: int = Query(ge=1, le=MAX_DB_ID, description="width of the box, photo pixels"),
    h: int = Query(ge=1, le=MAX_DB_ID, description="height of the box, photo pixels"),
    width: int | None = Query(
        None,
        ge=1,
        le=MAX_REGION_SIDE,
        description="output width in pixels (at most w: crops are never enlarged); "
        "default w, the original's own resolution",
    ),
) -> Response:
    """Pixels are the photo's own after EXIF rotation, the frame of the patch grid."""
    image, _ = service.image_access(session, user, image_id, Role.viewer)
    region = check_region(image.width, image.height, x, y, w, h, width)
    size = (image.width, image.height)
    sha = image.sha256
    # Decoding may wait for image memory: give the database connection back first.
    session.close()
    budget: ImageMemoryBudget = request.app.state.image_budget
    with _decode_errors(image_id), budget.hold(size[0] * size[1] * DECODE_BYTES_PER_PIXEL):
        data = run_at_low_priority(render_region, storage, sha, region, size)
    return Response(
        data,
        media_type="image/jpeg",
        headers={
            # A photo's pixels never change under its id, so a crop can be kept.
            "Cache-Control": "private, max-age=86400",
            "X-Content-Type-Options": "nosniff",
            "X-Region-Scale": f"{region.scale:.6f}",
        },
    )


__all__ = ["ImageRead", "router"]
