"""Receiving an upload's body: who may stream one now, how slowly, and the image pipeline.

A request body streams in for as long as the client takes, so nothing scarce is held
while it does: the route checks access, gives its database connection back, takes one
of the few upload slots (per user in the installation, and in this process) and reads
the body at a pace it enforces, cutting off one that all but stops.

The body is parsed on the event loop as it arrives: parsing holds the GIL wherever it
runs, and a worker thread between the socket and the parser only adds a hop per piece.
Everything that blocks (the files' checks, writes and database rows, the metadata CSV,
waiting for them at the end) runs on threads, and while too many files are in flight
the handler awaits the oldest one, then writes the rows of those checked, so the loop
keeps serving other requests.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager

import anyio.to_thread
from fastapi import FastAPI, Request
from sqlalchemy.orm import Session
from starlette.requests import ClientDisconnect
from starlette.types import Receive

from app.auth.models import User
from app.config import Settings
from app.errors import ProblemError
from app.images.schemas import UploadResult
from app.images.upload import UploadLimits, UploadProcessor
from app.multipart import BodyRefused
from app.opencounts import CapReached, Counts, OpenCounts, open_counts
from app.projects.models import Project
from app.storage import Storage

# Seconds a refused upload is told to wait: an upload in progress usually ends sooner.
UPLOAD_RETRY_AFTER_S = 5


class BodyStalled(BodyRefused):
    """The body arrives too slowly to be worth waiting for (408); the connection is
    closed after the answer, since the rest of the body is never read."""

    def __init__(self, detail: str) -> None:
        super().__init__(408, detail)
        self.extra["headers"] = {"Connection": "close"}


class UploadSlots:
    """Uploads streaming in at once, at most ``per_user`` per user (counted by
    ``counts``: for the installation where it has Redis) and ``total`` in this process."""

    def __init__(self, per_user: int, total: int, counts: Counts | None = None) -> None:
        self.per_user = per_user
        self.total = total
        self._open = counts if counts is not None else OpenCounts()

    @property
    def in_flight(self) -> int:
        return self._open.total

    def reserve(self, user_id: int) -> Callable[[], None]:
        """Take a slot for ``user_id`` and return the function that gives it back (safe
        to call twice); a ProblemError (429 for the user's cap, 503 for the server's)
        with Retry-After when none is free."""
        retry = {"Retry-After": str(UPLOAD_RETRY_AFTER_S), "Connection": "close"}
        try:
            return self._open.hold(user_id, self.per_user, self.total)
        except CapReached as exc:
            full = exc.which
        if full == "key":
            raise ProblemError(
                429,
                f"you already have {self.per_user} uploads or imports in progress; "
                "wait for one to finish, then send this one again",
                headers=retry,
            )
        raise ProblemError(
            503,
            f"the server is receiving its maximum of {self.total} uploads at once; "
            f"retry in {UPLOAD_RETRY_AFTER_S} s",
            headers=retry,
        )


def upload_slots(app: FastAPI) -> UploadSlots:
    """The app's upload slots, made on first use (called on the event loop only)."""
    slots: UploadSlots | None = getattr(app.state, "upload_slots", None)
    if slots is None:
        settings: Settings = app.state.settings
        slots = UploadSlots(
            settings.uploads_per_user,
            settings.uploads_max_concurrent,
            open_counts(settings, "uploads"),
        )
        app.state.upload_slots = slots
    return slots


@asynccontextmanager
async def upload_in_progress(request: Request, session: Session, user: User) -> AsyncIterator[None]:
    """Hold an upload slot of ``user`` for the block, with the request's database
    connection given back first (the objects it loaded stay usable: sessions do not
    expire them on commit); the session takes a connection again when next used."""
    release = upload_slots(request.app).reserve(user.id)
    try:
        await anyio.to_thread.run_sync(session.commit)
        yield
    finally:
        release()


async def paced_body(receive: Receive, settings: Settings) -> AsyncIterator[bytes]:
    """The request body's pieces as they arrive; BodyStalled when fewer than the
    settings' minimum rate of bytes arrive in a stretch of ``upload_stall_timeout_s``
    seconds spent waiting for them (time the caller spends on the pieces does not
    count), ClientDisconnect when the client goes."""
    window = settings.upload_stall_timeout_s
    needed = max(1, math.ceil(settings.upload_min_bytes_per_s * window))
    loop = asyncio.get_running_loop()
    arrived, waited = 0, 0.0
    while True:
        started = loop.time()
        try:
            # Cancelling a receive that waits loses nothing: the server keeps the bytes.
            message = await asyncio.wait_for(receive(), timeout=max(0.0, window - waited))
        except TimeoutError:
            message = None
        waited += loop.time() - started
        if message is not None:
            if message["type"] == "http.disconnect":
                raise ClientDisconnect()
            body: bytes = message.get("body", b"")
            arrived += len(body)
            if body:
                yield body
            if not message.get("more_body", False):
                return
        if waited >= window:
            if arrived < needed:
                raise BodyStalled(
                    f"the upload stalled: {arrived:,} bytes arrived in {window:g} s "
                    f"(at least {needed:,} expected); files received in full are kept, "
                    "send the rest again"
                )
            arrived, waited = 0, 0.0


async def drive_upload(body: AsyncIterator[bytes], processor: UploadProcessor) -> UploadResult:
    """Feed the request body to ``processor`` and return each file's outcome. What it
    raises (BodyRefused, ClientDisconnect, a storage failure) is raised here, after
    the files received in full have been stored and recorded; the rest of the body is
    then left unread."""
    try:
        async for piece in body:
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
    """Stream a multipart upload through the image pipeline within the settings' limits
    and pace, holding one of ``user``'s upload slots and no database connection while
    the body arrives.

    An aborted, stalled or disconnected upload answers a problem that lists the files
    already stored (they are kept).
    """
    async with upload_in_progress(request, session, user):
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
            return await drive_upload(paced_body(request.receive, settings), processor)
        except BodyRefused as exc:
            raise ProblemError(
                exc.status, exc.detail, files=processor.outcomes, **exc.extra
            ) from None
        except ClientDisconnect:
            raise ProblemError(
                400, "client disconnected during upload", files=processor.outcomes
            ) from None
