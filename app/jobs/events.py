"""Job change feeds for server-sent event streams, one database poll per project.

An open event stream holds no database connection: one feed per project polls the jobs
table once a second with a short session of its own and hands each change to every
stream of that project, so a thousand open streams cost one query a second, not a
thousand, and never take connections from the pool that other requests need. Streams
are capped per user, since any viewer can open them.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as dt
import json
import logging
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from typing import Any

from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from app.jobs import service
from app.jobs.schemas import JobOut
from app.opencounts import CapReached, Counts, OpenCounts

log = logging.getLogger(__name__)

# Changes a stream may fall behind by before it is closed (its EventSource reconnects
# and starts again from the current state).
STREAM_BACKLOG = 1000
# Jobs whose latest state a feed remembers, to greet a new stream with.
SNAPSHOT_JOBS = 200
# Streams woken together with a poll's changes before the feed yields to the loop.
PUBLISH_SLICE = 25


class TooManyStreams(Exception):
    """The user has as many streams open as allowed (answer 429)."""

    def __init__(self, limit: int) -> None:
        super().__init__(f"at most {limit} open event streams per user; close one first")
        self.limit = limit


class StreamLagged(Exception):
    """The stream did not keep up with its project's changes."""


@dataclass
class _Feed:
    """One project's poller and the queues of the streams listening to it."""

    project_id: int
    listeners: set[asyncio.Queue[bytes | None]] = field(default_factory=set)
    # job id -> (updated_at, its latest state as a server-sent event).
    latest: dict[int, tuple[str, bytes]] = field(default_factory=dict)
    ready: asyncio.Event = field(default_factory=asyncio.Event)
    task: asyncio.Task[None] | None = None


def sse_event(job: dict[str, Any], text: str) -> bytes:
    """One job's state as a server-sent event (made once, sent to every stream)."""
    return f"id: {job['id']}-{job['updated_at']}\nevent: job\ndata: {text}\n\n".encode()


class JobEventHub:
    """Per-project job feeds shared by all event streams of one app instance; the
    per-user cap is counted by ``counts`` (app.opencounts.open_counts)."""

    def __init__(
        self,
        sessionmaker: Callable[[], Session],
        *,
        per_user_limit: int,
        poll_s: float = 1.0,
        counts: Counts | None = None,
    ) -> None:
        self.sessionmaker = sessionmaker
        self.per_user_limit = per_user_limit
        self.poll_s = poll_s
        self._feeds: dict[int, _Feed] = {}
        self._open = counts if counts is not None else OpenCounts()

    def open_streams(self, user_id: int) -> int:
        return self._open.of(user_id)

    def reserve(self, user_id: int) -> Callable[[], None]:
        """Count one more open stream of ``user_id`` and return the function that ends
        it (safe to call twice); raise TooManyStreams when the user already has the
        most allowed."""
        try:
            return self._open.hold(user_id, self.per_user_limit)
        except CapReached:
            raise TooManyStreams(self.per_user_limit) from None

    @contextlib.asynccontextmanager
    async def subscribe(self, project_id: int) -> AsyncIterator[asyncio.Queue[bytes | None]]:
        """A queue that first receives the project's recent jobs, then each change,
        each as a whole server-sent ``job`` event (a JobOut); None in it means the
        stream fell behind."""
        feed = self._feeds.get(project_id)
        if feed is None:
            feed = self._feeds[project_id] = _Feed(project_id)
            feed.task = asyncio.create_task(self._run(feed))
        queue: asyncio.Queue[bytes | None] = asyncio.Queue(STREAM_BACKLOG)
        try:
            await feed.ready.wait()
            for _, event in sorted(feed.latest.values()):
                queue.put_nowait(event)
            feed.listeners.add(queue)
            yield queue
        finally:
            feed.listeners.discard(queue)
            if not feed.listeners and feed.task is not None and self._feeds.get(project_id) is feed:
                del self._feeds[project_id]
                feed.task.cancel()

    def _poll(self, project_id: int, since: dt.datetime | None) -> list[dict[str, Any]]:
        with self.sessionmaker() as session:
            jobs = service.jobs_changed_since(session, project_id, since)
            return [JobOut.model_validate(j).model_dump(mode="json") for j in jobs]

    async def _run(self, feed: _Feed) -> None:
        since: dt.datetime | None = None
        while True:
            try:
                changed = await run_in_threadpool(self._poll, feed.project_id, since)
            except asyncio.CancelledError:
                raise
            except Exception:
                # A database hiccup: keep the streams open and try again next tick.
                log.warning("job feed poll failed", exc_info=True)
                changed = []
            events: list[bytes] = []
            for job in changed:
                updated = dt.datetime.fromisoformat(job["updated_at"])
                since = updated if since is None or updated > since else since
                # Timestamps can tie; compare the whole body to avoid repeats.
                text = json.dumps(job, sort_keys=True)
                event = sse_event(job, text)
                previous = feed.latest.get(job["id"])
                if previous is not None and previous[1] == event:
                    continue
                feed.latest[job["id"]] = (job["updated_at"], event)
                events.append(event)
            if events:
                await self._publish(feed, b"".join(events))
            self._trim(feed)
            if since is not None:
                # Re-read the last instant next time: rows committed in the same
                # timestamp tick as the newest one would otherwise be missed.
                since = since - dt.timedelta(milliseconds=1)
            feed.ready.set()
            await asyncio.sleep(self.poll_s)

    @staticmethod
    async def _publish(feed: _Feed, events: bytes) -> None:
        """Hand a poll's changes to every stream, PUBLISH_SLICE streams at a time: each
        stream woken costs the event loop a write, and hundreds woken at once would
        hold up every other request for the whole round."""
        for n, queue in enumerate(list(feed.listeners), start=1):
            try:
                queue.put_nowait(events)
            except asyncio.QueueFull:
                feed.listeners.discard(queue)
                with contextlib.suppress(asyncio.QueueEmpty):
                    queue.get_nowait()
                queue.put_nowait(None)
            if n % PUBLISH_SLICE == 0:
                await asyncio.sleep(0)  # let those streams write and other requests run

    @staticmethod
    def _trim(feed: _Feed) -> None:
        if len(feed.latest) > SNAPSHOT_JOBS:
            newest = sorted(feed.latest.items(), key=lambda item: item[1][0])[-SNAPSHOT_JOBS:]
            feed.latest = dict(newest)
