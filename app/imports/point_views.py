"""``/api/v1/projects/{project_id}/point-imports``: CoralNet exports and points CSVs as
cell labels, in two steps: ``/preview`` (what the file holds, the mapping to confirm;
stores nothing) and the import itself (the file again, with the confirmed mapping).

The file arrives as multipart/form-data (field ``file``; the import adds ``mapping``,
a JSON object of code -> class name, "Unclassified" or null for skip), read within a
fixed limit as it streams, with no database connection held meanwhile.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any

import anyio.to_thread
from fastapi import APIRouter, HTTPException, Query, Request
from sqlalchemy.orm import Session
from starlette.requests import ClientDisconnect

from app import multipart
from app.auth.deps import AnnotatorAccess
from app.deps import SessionDep, SettingsDep
from app.errors import problem_responses
from app.flows import point_import
from app.imports.point_schemas import PointFileRead, PointImportResult
from app.imports.points import MAX_POINT_FILE_BYTES, Coordinates, PointFileError

router = APIRouter(prefix="/projects/{project_id}/point-imports", tags=["imports"])

FILE_FIELD = "file"
MAPPING_FIELD = "mapping"
MAX_MAPPING_BYTES = 1024 * 1024
# The file, the mapping and the multipart framing around them.
MAX_BODY_BYTES = MAX_POINT_FILE_BYTES + MAX_MAPPING_BYTES + 64 * 1024
UNLIMITED_BODY = 2**62  # the app-wide JSON limit does not apply; MAX_BODY_BYTES does

COORDINATES_QUERY = Query(
    "auto",
    description="points CSVs: `pixel`, `fraction` (0..1 of the image size) or `auto` "
    "(fractions when every coordinate is within 0..1); CoralNet exports are pixels",
)


def _body(with_mapping: bool) -> dict[str, Any]:
    properties: dict[str, Any] = {
        FILE_FIELD: {
            "type": "string",
            "format": "binary",
            "description": "CoralNet annotation export (Name, Row, Column, Label, ...) or a "
            "points CSV (image, x, y, label); UTF-8, comma, semicolon or tab separated",
        }
    }
    if with_mapping:
        properties[MAPPING_FIELD] = {
            "type": "string",
            "description": 'JSON object, code -> class name or index, "Unclassified", or '
            'null / "skip"; e.g. {"Sand": "Background", "Off": null}',
        }
    required = [FILE_FIELD, MAPPING_FIELD] if with_mapping else [FILE_FIELD]
    return {
        "requestBody": {
            "required": True,
            "content": {
                multipart.MULTIPART: {
                    "schema": {"type": "object", "required": required, "properties": properties}
                }
            },
        }
    }


@dataclass
class _Field:
    """One form field's bytes, refused past its own limit (a PartSink)."""

    limit: int
    what: str
    filename: str | None = None
    content: bytearray = field(default_factory=bytearray)

    def data(self, chunk: memoryview) -> None:
        if len(self.content) + len(chunk) > self.limit:
            raise multipart.BodyRefused(413, f"{self.what} is larger than {self.limit:,} bytes")
        self.content += chunk

    def end(self) -> None:
        return None


async def _receive(request: Request, names: tuple[str, ...]) -> dict[str, _Field]:
    media, options = multipart.media_type(request.headers.get("content-type"))
    if media != multipart.MULTIPART:
        raise HTTPException(415, f"send the file as multipart/form-data (field '{FILE_FIELD}')")
    multipart.check_declared_length(request.headers.get("content-length"), MAX_BODY_BYTES)
    limits = {
        FILE_FIELD: (MAX_POINT_FILE_BYTES, "the file"),
        MAPPING_FIELD: (MAX_MAPPING_BYTES, "the mapping"),
    }
    fields: dict[str, _Field] = {}

    def on_part(headers: multipart.PartHeaders) -> _Field | None:
        if headers.name not in names:
            return None
        if headers.name in fields:
            raise multipart.BodyRefused(422, f"the '{headers.name}' field appears more than once")
        limit, what = limits[headers.name]
        fields[headers.name] = _Field(limit, what, headers.filename)
        return fields[headers.name]

    reader = multipart.MultipartReader(
        multipart.boundary_of(options), on_part, max_bytes=MAX_BODY_BYTES
    )
    try:
        await reader.read(request.stream())
    except ClientDisconnect:
        raise HTTPException(400, "client disconnected during upload") from None
    for name in names:
        if name not in fields:
            raise HTTPException(422, f"no '{name}' field in the form")
    return fields


def _filename(part: _Field) -> str:
    name = (part.filename or "points.csv").replace("\\", "/").rsplit("/", 1)[-1]
    return "".join(ch for ch in name if ch.isprintable())[:255] or "points.csv"


def _mapping(part: _Field) -> dict[str, Any]:
    try:
        value = json.loads(bytes(part.content).decode("utf-8"))
    except (UnicodeDecodeError, ValueError):
        raise HTTPException(422, "the mapping is not a JSON object") from None
    if not isinstance(value, dict) or not all(
        item is None or (isinstance(item, str | int) and not isinstance(item, bool))
        for item in value.values()
    ):
        raise HTTPException(
            422, "the mapping must be a JSON object of code -> class name, index or null"
        )
    return value


def _release(session: Session) -> None:
    # The access check ran a query; end its transaction so the connection goes back to
    # the pool while the body streams (objects stay readable: expire_on_commit is off).
    session.commit()


def _file_error(exc: PointFileError) -> HTTPException:
    return HTTPException(422, f"{exc}; nothing was stored")


@router.post(
    "/preview",
    openapi_extra=_body(with_mapping=False),
    responses=problem_responses(400, 413, 415, 422),
    summary="Read a point file against the project: codes, counts, suggested mapping, bad rows",
    max_body_size=UNLIMITED_BODY,
)
async def preview_points(
    request: Request,
    access: AnnotatorAccess,
    session: SessionDep,
    coordinates: Coordinates = COORDINATES_QUERY,
) -> PointFileRead:
    _release(session)
    fields = await _receive(request, (FILE_FIELD,))
    part = fields[FILE_FIELD]
    try:
        return await anyio.to_thread.run_sync(
            lambda: point_import.preview(
                session, access.project, _filename(part), bytes(part.content), coordinates
            )
        )
    except PointFileError as exc:
        raise _file_error(exc) from None


@router.post(
    "",
    openapi_extra=_body(with_mapping=True),
    responses=problem_responses(400, 409, 413, 415, 422),
    summary="Import a point file's cells with the confirmed code mapping",
    max_body_size=UNLIMITED_BODY,
)
async def import_points(
    request: Request,
    access: AnnotatorAccess,
    session: SessionDep,
    settings: SettingsDep,
    coordinates: Coordinates = COORDINATES_QUERY,
    replace_reviewed: bool = Query(
        False, description="overwrite cells a reviewer already labelled (default: keep them)"
    ),
) -> PointImportResult:
    _release(session)
    fields = await _receive(request, (FILE_FIELD, MAPPING_FIELD))
    part = fields[FILE_FIELD]
    mapping = _mapping(fields[MAPPING_FIELD])
    try:
        return await anyio.to_thread.run_sync(
            lambda: point_import.import_points(
                session,
                access.project,
                access.user,
                _filename(part),
                bytes(part.content),
                mapping,
                settings,
                coordinates=coordinates,
                replace_reviewed=replace_reviewed,
            )
        )
    except PointFileError as exc:
        session.rollback()
        raise _file_error(exc) from None
