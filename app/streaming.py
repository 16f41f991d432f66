"""Request bodies read chunk by chunk from a worker thread.

Upload parsing runs in a thread (it hashes, writes and decodes); the body still has to
come from the event loop, so each chunk is fetched with ``anyio.from_thread.run``.
"""

from __future__ import annotations

from collections.abc import AsyncIterator, Iterator

import anyio.from_thread
import anyio.to_thread
from fastapi import Request
from sqlalchemy.orm import Session
from starlette.requests import ClientDisconnect

from app.auth.models import User
from app.config import Settings
from app.errors import ProblemError
from app.images.schemas import UploadResult
from app.images.upload import UploadAborted, UploadLimits, UploadProcessor
from app.projects.models import Project
from app.storage import Storage


async def _next_chunk(stream: AsyncIterator[bytes]) -> bytes | None:
    try:
        return await stream.__anext__()
    except StopAsyncIteration:
        return None


def body_chunks(request: Request) -> Iterator[bytes]:
    """The request body as an iterator for a worker thread (started by anyio.to_thread)."""
    stream = request.stream().__aiter__()
    while True:
        chunk = anyio.from_thread.run(_next_chunk, stream)
        if chunk is None:
            return
        if chunk:
            yield chunk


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
        limits=UploadLimits(
            max_file_bytes=settings.max_upload_bytes,
            max_request_bytes=settings.max_request_bytes,
            max_pixels=settings.max_image_pixels,
        ),
        boundary=boundary,
    )
    try:
        return await anyio.to_thread.run_sync(processor.run, body_chunks(request))
    except UploadAborted as exc:
        raise ProblemError(exc.status, exc.detail, files=processor.outcomes) from None
    except ClientDisconnect:
        raise ProblemError(
            400, "client disconnected during upload", files=processor.outcomes
        ) from None
