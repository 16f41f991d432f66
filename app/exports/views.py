"""``GET /api/v1/projects/{project_id}/exports/{kind}``: streamed downloads."""

from __future__ import annotations

import enum
from collections.abc import Iterator

from fastapi import APIRouter, Request
from fastapi.responses import StreamingResponse
from sqlalchemy.orm import Session, sessionmaker

from app.auth.deps import ViewerAccess
from app.errors import problem_responses
from app.exports import service
from app.exports.registry import EXPORTS
from app.serving.service import serving

router = APIRouter(prefix="/projects/{project_id}/exports", tags=["exports"])

# Bytes per chunk sent to the client; rows are tiny, so they are grouped.
FLUSH_BYTES = 64 * 1024


class ExportKind(enum.StrEnum):
    """The export names (kept equal to ``registry.EXPORTS``'s keys; a test checks)."""

    cells = "cells"
    image_labels = "image-labels"
    cover_images = "cover-images"
    cover_sites = "cover-sites"
    cover_surveys = "cover-surveys"
    cover_levels = "cover-levels"
    coco = "coco"
    coralnet = "coralnet"
    geojson = "geojson"


def _stream(
    factory: sessionmaker[Session], kind: str, project: service.ExportProject
) -> Iterator[bytes]:
    # The request's session is closed once the response starts; the stream has its own.
    with factory() as session:
        pending: list[str] = []
        size = 0
        shown = serving(session, project.id).version
        records = service.iter_records(session, project, shown)
        for piece in EXPORTS[kind].render(project, records):
            pending.append(piece)
            size += len(piece)
            if size >= FLUSH_BYTES:
                yield "".join(pending).encode()
                pending, size = [], 0
        if pending:
            yield "".join(pending).encode()


@router.get(
    "/{kind}",
    summary="Download an export of the project",
    description=(
        "Streams one of: `cells` (CSV, one row per grid cell: box, label, source "
        "human/model, model version, class probabilities), `image-labels` (CSV), "
        "`cover-images` and `cover-sites` (CSV, percent cover per class; reviewed labels "
        "where present, else the active or latest prediction, named in `source`; with the "
        "sample size, 95 % interval and cover corrected for the model's confusions), "
        "`cover-surveys` (CSV, per survey and per site and survey) and `cover-levels` "
        "(CSV, every level: project, survey, site, site x survey, transect), "
        "`coco` (COCO JSON, each cell a polygon annotation of its class), `coralnet` "
        "(CoralNet point CSV: Name, Row, Column, Label at cell centres) and `geojson` "
        "(points for images with coordinates, percent cover as properties)."
    ),
    response_class=StreamingResponse,
    responses={
        200: {
            "description": "The export file",
            "content": {
                "text/csv": {"schema": {"type": "string"}},
                "application/json": {"schema": {"type": "object"}},
                "application/geo+json": {"schema": {"type": "object"}},
            },
        },
        **problem_responses(401, 403, 404, 422),
    },
)
def download_export(kind: ExportKind, request: Request, access: ViewerAccess) -> StreamingResponse:
    fmt = EXPORTS[kind.value]
    project = service.export_project(access.project)
    filename = f"project-{project.id}-{fmt.filename}"
    return StreamingResponse(
        _stream(request.app.state.sessionmaker, kind.value, project),
        media_type=fmt.media_type,
        headers={"Content-Disposition": f'attachment; filename="{filename}"'},
    )
