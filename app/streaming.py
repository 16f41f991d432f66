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

# The server hands the body over in socket-sized pieces (~64 KiB); fetching them in
# batches saves a hop between the worker thread and the event loop for each piece.
BATCH_BYTES = 1024 * 1024


async def _next_batch(stream: AsyncIterator[bytes], min_bytes: int) -> bytes | None:
    """The next pieces of the body joined, at least ``min_bytes`` unless it ends first;
    None at the end."""
    pieces: list[bytes] = []
    size = 0
    while size < min_bytes:
        try:
            piece = await stream.__anext__()
        except StopAsyncIteration:
            break
        pieces.append(piece)
        size += len(piece)
    if not pieces:
        return None
    return pieces[0] if len(pieces) == 1 else b"".join(pieces)


def body_chunks(request: Request, min_bytes: int = BATCH_BYTES) -> Iterator[bytes]:
    """The request body as an iterator for a worker thread (started by anyio.to_thread),
    in chunks of about ``min_bytes``."""
    stream = request.stream().__aiter__()
    while True:
        chunk = anyio.from_thread.run(_next_batch, stream, min_bytes)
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
        limits=UploadLimits.from_settings(settings),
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
