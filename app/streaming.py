"""Request bodies read ahead on the event loop and consumed from a worker thread.

Upload parsing runs in a thread (it hashes, writes and checks); the body still has to
come from the event loop. A pump task on the loop reads the body into a small queue
while the thread processes what came before, so receiving and processing overlap
instead of taking turns.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import TypeVar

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
T = TypeVar("T")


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


async def consume_body_in_thread(
    request: Request, consume: Callable[[Iterator[bytes]], T], max_bytes: int
) -> T:
    """Run ``consume`` in a worker thread on the request body's pieces, read ahead
    on the event loop (up to ``max_bytes``; past that the pieces simply stop). What
    ``consume`` raises, the client going away included (ClientDisconnect), is
    raised here, and the rest of the body is then left unread."""
    send, receive = anyio.create_memory_object_stream[_Batch](READ_AHEAD)
    failure: Exception | None = None
    async with anyio.create_task_group() as pumping, receive:
        pumping.start_soon(_pump, request, send, max_bytes)
        try:
            result = await anyio.to_thread.run_sync(consume, _pieces(receive))
        except Exception as exc:  # raised below, outside the task group (no wrapping)
            failure = exc
        finally:
            pumping.cancel_scope.cancel()
    if failure is not None:
        raise failure
    return result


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
        return await consume_body_in_thread(request, processor.run, settings.max_request_bytes)
    except UploadAborted as exc:
        raise ProblemError(exc.status, exc.detail, files=processor.outcomes) from None
    except ClientDisconnect:
        raise ProblemError(
            400, "client disconnected during upload", files=processor.outcomes
        ) from None
