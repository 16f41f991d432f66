"""Request bodies read ahead on the event loop and consumed from a worker thread.

Upload parsing runs in a thread (it hashes, writes and checks); the body still has to
come from the event loop. A pump task on the loop reads the body into a small queue
while the thread processes what came before, so receiving and processing overlap
instead of taking turns.
"""

from __future__ import annotations

from collections.abc import Iterator

import anyio
import anyio.from_thread
import anyio.to_thread
from anyio.streams.memory import MemoryObjectReceiveStream, MemoryObjectSendStream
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

# The server hands the body over in socket-sized pieces (~64 KiB); passing them to the
# thread in batches saves a hop per piece. Up to READ_AHEAD batches wait in the queue.
BATCH_BYTES = 1024 * 1024
READ_AHEAD = 8

_Batch = list[bytes] | BaseException


async def _pump(request: Request, send: MemoryObjectSendStream[_Batch], max_bytes: int) -> None:
    """Read the body into ``send`` in batches, stopping once past ``max_bytes`` (the
    reader refuses the request then); a failure (the client went away) is passed on
    for the reader to raise. Closing ``send`` marks the end."""
    async with send:
        batch: list[bytes] = []
        size = total = 0
        try:
            async for piece in request.stream():
                if not piece:
                    continue
                batch.append(piece)
                size += len(piece)
                total += len(piece)
                if total > max_bytes:
                    break
                if size >= BATCH_BYTES:
                    await send.send(batch)
                    batch, size = [], 0
        except Exception as exc:  # the reader raises it, in the request's thread
            if batch:
                await send.send(batch)  # the files completed before it are kept
            await send.send(exc)
            return
        if batch:
            await send.send(batch)


def _pieces(receive: MemoryObjectReceiveStream[_Batch]) -> Iterator[bytes]:
    """The body pieces the pump queued, for the worker thread."""
    while True:
        try:
            batch = anyio.from_thread.run(receive.receive)
        except anyio.EndOfStream:
            return
        if isinstance(batch, BaseException):
            raise batch
        yield from batch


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
    send, receive = anyio.create_memory_object_stream[_Batch](READ_AHEAD)
    failure: UploadAborted | ClientDisconnect | None = None
    async with anyio.create_task_group() as pumping, receive:
        pumping.start_soon(_pump, request, send, settings.max_request_bytes)
        try:
            return await anyio.to_thread.run_sync(processor.run, _pieces(receive))
        except (UploadAborted, ClientDisconnect) as exc:
            failure = exc
        finally:
            pumping.cancel_scope.cancel()  # the rest of a refused body is not read
    if isinstance(failure, UploadAborted):
        raise ProblemError(failure.status, failure.detail, files=processor.outcomes)
    raise ProblemError(400, "client disconnected during upload", files=processor.outcomes)
