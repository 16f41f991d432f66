"""``POST /api/v1/projects/{project_id}/imports``: a zip of a DeepSeagrass-style tree.

The archive is streamed to a temporary file (zip needs seeking to its directory), with
the request limit enforced as bytes arrive, then imported in a worker thread.
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable
from dataclasses import asdict
from typing import IO, Any

import anyio.to_thread
from fastapi import APIRouter, HTTPException, Query, Request
from python_multipart.exceptions import MultipartParseError
from python_multipart.multipart import MultipartParser, parse_options_header
from starlette.requests import ClientDisconnect

from app.auth.deps import AnnotatorAccess
from app.deps import SessionDep, SettingsDep, StorageDep
from app.errors import problem_responses
from app.flows.uploads import after_import
from app.images.upload import UploadLimits
from app.imports import service
from app.imports.archive import ArchiveError
from app.imports.schemas import ImportedFileRead, ImportResult

router = APIRouter(tags=["imports"])

UNLIMITED_BODY = 2**62
ZIP_TYPES = frozenset({b"application/zip", b"application/x-zip-compressed"})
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


class _ZipPart:
    """Collects the ``file`` part of a multipart body into ``target``."""

    def __init__(self, target: IO[bytes], boundary: bytes) -> None:
        self.target = target
        self.found = False
        self.ended = False
        self._in_file = False
        self._field = bytearray()
        self._value = bytearray()
        self._headers: dict[str, bytes] = {}
        callbacks: dict[str, Callable[..., None]] = {
            "on_part_begin": self._begin,
            "on_header_field": lambda d, s, e: self._field.extend(d[s:e]),
            "on_header_value": lambda d, s, e: self._value.extend(d[s:e]),
            "on_header_end": self._header_end,
            "on_headers_finished": self._headers_finished,
            "on_part_data": self._data,
            "on_end": self._end,
        }
        self.parser = MultipartParser(boundary, callbacks)  # type: ignore[arg-type]

    def _begin(self) -> None:
        self._headers = {}
        self._in_file = False

    def _header_end(self) -> None:
        self._headers[self._field.decode("latin-1").lower()] = bytes(self._value)
        self._field.clear()
        self._value.clear()

    def _headers_finished(self) -> None:
        _, options = parse_options_header(self._headers.get("content-disposition", b""))
        if options.get(b"name") == FIELD.encode() and not self.found:
            self._in_file = self.found = True

    def _data(self, data: bytes, start: int, end: int) -> None:
        if self._in_file:
            self.target.write(data[start:end])

    def _end(self) -> None:
        self.ended = True


async def _receive_zip(request: Request, target: IO[bytes], limit: int) -> None:
    media_type, options = parse_options_header(request.headers.get("content-type", ""))
    multipart: _ZipPart | None = None
    if media_type == b"multipart/form-data":
        boundary = options.get(b"boundary")
        if not boundary or len(boundary) > 200:
            raise HTTPException(400, "multipart/form-data without a valid boundary parameter")
        multipart = _ZipPart(target, boundary)
    elif media_type not in ZIP_TYPES:
        raise HTTPException(
            415, f"send the zip as multipart/form-data (field '{FIELD}') or as application/zip"
        )
    declared = request.headers.get("content-length", "")
    if declared.isdigit() and int(declared) > limit:
        raise HTTPException(413, f"request body exceeds the limit of {limit:,} bytes")
    received = 0
    try:
        async for chunk in request.stream():
            received += len(chunk)
            if received > limit:
                raise HTTPException(413, f"request body exceeds the limit of {limit:,} bytes")
            if multipart is None:
                target.write(chunk)
                continue
            try:
                multipart.parser.write(chunk)
            except MultipartParseError as exc:
                raise HTTPException(400, f"malformed multipart body: {exc}") from None
    except ClientDisconnect:
        raise HTTPException(400, "client disconnected during upload") from None
    if multipart is not None:
        multipart.parser.finalize()
        if not multipart.ended:
            raise HTTPException(400, "multipart body ended before its closing boundary")
        if not multipart.found:
            raise HTTPException(422, f"no '{FIELD}' part in the multipart body")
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
    response_model=ImportResult,
    openapi_extra=_BODY,
    responses=problem_responses(400, 401, 403, 404, 413, 415, 422),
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
    with tempfile.TemporaryFile(prefix="seagrass-import-") as spool:
        await _receive_zip(request, spool, settings.max_request_bytes)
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
                )
            )
        except ArchiveError as exc:
            raise HTTPException(exc.status, str(exc)) from None
    await anyio.to_thread.run_sync(after_import, session, access.project, access.user, report)
    return _result(report)
