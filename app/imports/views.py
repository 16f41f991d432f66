"""``POST /api/v1/projects/{project_id}/imports``: a zip of a DeepSeagrass-style tree.

The archive is streamed to a temporary file (zip needs seeking to its directory), with
the request limit and pace enforced as bytes arrive and one of the user's upload slots
held, but no database connection, then imported in a worker thread.
"""

from __future__ import annotations

import tempfile
from collections.abc import AsyncIterator
from dataclasses import asdict
from typing import IO, Any

import anyio.to_thread
from fastapi import APIRouter, HTTPException, Query, Request
from starlette.requests import ClientDisconnect

from app import multipart
from app.auth.deps import AnnotatorAccess
from app.deps import SessionDep, SettingsDep, StorageDep
from app.errors import problem_responses
from app.flows.after_import import after_import
from app.images.upload import UploadLimits
from app.imports import service
from app.imports.archive import ArchiveError
from app.imports.schemas import ImportedFileRead, ImportResult
from app.streaming import paced_body, upload_in_progress

router = APIRouter(tags=["imports"])

UNLIMITED_BODY = 2**62
ZIP_TYPES = frozenset({"application/zip", "application/x-zip-compressed"})
FIELD = "file"

_BODY: dict[str, Any] = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": [FIELD],
                    "properties": {
                        FIELD: {
                            "type": "string",
                            "format": "binary",
                            "description": "Zip of ROOT/<Class>/*.jpg (folder = image label); "
                            "an optional top-level metadata.csv is applied as on upload.",
                        }
                    },
                }
            },
            "application/zip": {"schema": {"type": "string", "format": "binary"}},
        },
    }
}


class _ZipSink:
    """Writes the ``file`` part's bytes to the spool file."""

    def __init__(self, target: IO[bytes]) -> None:
        self.target = target

    def data(self, chunk: memoryview) -> None:
        self.target.write(chunk)

    def end(self) -> None:
        return None


def _zip_media(request: Request, limit: int) -> tuple[str, dict[bytes, bytes]]:
    """The body's media type and its options, refused before any of it is read."""
    media, options = multipart.media_type(request.headers.get("content-type"))
    if media not in ZIP_TYPES and media != multipart.MULTIPART:
        raise HTTPException(
            415, f"send the zip as multipart/form-data (field '{FIELD}') or as application/zip"
        )
    multipart.check_declared_length(request.headers.get("content-length"), limit)
    return media, options


async def _receive_zip(
    body: AsyncIterator[bytes],
    media: str,
    options: dict[bytes, bytes],
    target: IO[bytes],
    limit: int,
) -> None:
    try:
        if media in ZIP_TYPES:
            received = 0
            async for chunk in body:
                received += len(chunk)
                if received > limit:
                    raise multipart.BodyRefused(413, multipart.too_large(limit))
                target.write(chunk)
        else:
            found: list[_ZipSink] = []

            def on_part(headers: multipart.PartHeaders) -> _ZipSink | None:
                if headers.name != FIELD or found:
                    return None
                found.append(_ZipSink(target))
                return found[0]

            boundary = multipart.boundary_of(options)
            await multipart.MultipartReader(boundary, on_part, max_bytes=limit).read(body)
            if not found:
                raise multipart.BodyRefused(422, f"no '{FIELD}' part in the multipart body")
    except ClientDisconnect:
        raise HTTPException(400, "client disconnected during upload") from None
    target.flush()
    target.seek(0)


def _result(report: service.ImportReport) -> ImportResult:
    return ImportResult(
        stored=report.count("stored"),
        duplicate=report.count("duplicate"),
        rejected=report.count("rejected"),
        labelled=report.labelled,
        files=[ImportedFileRead(**asdict(f)) for f in report.files],
        metadata=report.metadata,
    )


@router.post(
    "/projects/{project_id}/imports",
    openapi_extra=_BODY,
    responses=problem_responses(400, 401, 403, 404, 408, 413, 415, 422, 429, 503),
    summary="Import a zip of a DeepSeagrass-style folder tree (folder names = image labels)",
    # Not the app-wide JSON body limit: the archive is capped at SEAGRASS_MAX_REQUEST_BYTES
    # as it streams in (and its members by SEAGRASS_MAX_UPLOAD_BYTES each).
    max_body_size=UNLIMITED_BODY,
)
async def import_archive(
    request: Request,
    access: AnnotatorAccess,
    session: SessionDep,
    storage: StorageDep,
    settings: SettingsDep,
    overwrite_labels: bool = Query(
        False, description="replace image labels that differ from the folder's class"
    ),
) -> ImportResult:
    media, options = _zip_media(request, settings.max_request_bytes)
    async with upload_in_progress(request, session, access.user):
        with tempfile.TemporaryFile(prefix="seagrass-import-") as spool:
            body = paced_body(request.receive, settings)
            await _receive_zip(body, media, options, spool, settings.max_request_bytes)
            limits = UploadLimits.from_settings(settings)
            try:
                report = await anyio.to_thread.run_sync(
                    lambda: service.import_zip(
                        session,
                        storage,
                        access.project,
                        access.user,
                        spool,
                        limits=limits,
                        max_total_bytes=settings.max_request_bytes,
                        overwrite_labels=overwrite_labels,
                        budget=request.app.state.image_budget,
                    )
                )
            except ArchiveError as exc:
                raise HTTPException(exc.status, str(exc)) from None
    await anyio.to_thread.run_sync(
        after_import, session, access.project, access.user, report, settings
    )
    return _result(report)
