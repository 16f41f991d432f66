"""A multipart upload received on the event loop and stored by the upload pipeline.

The body is parsed on the event loop as it arrives: parsing holds the GIL wherever it
runs, and a worker thread between the socket and the parser only adds a hop per piece.
Everything that blocks (the files' checks, writes and database rows, the metadata CSV,
waiting for them at the end) runs on threads, and while too many files are in flight
the handler awaits the oldest one, then writes the rows of those checked, so the loop
keeps serving other requests.
"""

from __future__ import annotations

import asyncio

import anyio.to_thread
from fastapi import Request
from sqlalchemy.orm import Session
from starlette.requests import ClientDisconnect

from app.auth.models import User
from app.config import Settings
from app.errors import ProblemError
from app.images.schemas import UploadResult
from app.images.upload import UploadLimits, UploadProcessor
from app.multipart import BodyRefused
from app.projects.models import Project
from app.storage import Storage


async def drive_upload(request: Request, processor: UploadProcessor) -> UploadResult:
    """Feed the request body to ``processor`` and return each file's outcome. What it
    raises (BodyRefused, ClientDisconnect, a storage failure) is raised here, after
    the files received in full have been stored and recorded; the rest of the body is
    then left unread."""
    try:
        async for piece in request.stream():
            if not piece:
                continue
            processor.feed(piece)
            while (oldest := processor.next_to_wait()) is not None:
                await asyncio.wrap_future(oldest)
                await anyio.to_thread.run_sync(processor.record_ready)
        processor.end()
    finally:
        await anyio.to_thread.run_sync(processor.close)
    return await anyio.to_thread.run_sync(processor.result)


async def receive_upload(
    request: Request,
    *,
    session: Session,
    storage: Storage,
    settings: Settings,
    project: Project,
    user: User,
    boundary: bytes,
) -> UploadResult:
    """Stream a multipart upload through the image pipeline within the settings' limits.

    An aborted or disconnected upload answers a problem that lists the files already
    stored (they are kept).
    """
    processor = UploadProcessor(
        session=session,
        storage=storage,
        project=project,
        user=user,
        limits=UploadLimits.from_settings(settings),
        boundary=boundary,
        budget=request.app.state.image_budget,
    )
    try:
        return await drive_upload(request, processor)
    except BodyRefused as exc:
        raise ProblemError(exc.status, exc.detail, files=processor.outcomes) from None
    except ClientDisconnect:
        raise ProblemError(
            400, "client disconnected during upload", files=processor.outcomes
        ) from None
