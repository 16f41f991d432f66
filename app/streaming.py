"""Request bodies read chunk by chunk from a worker thread.

Upload parsing runs in a thread (it hashes, writes and decodes); the body still has to
come from the event loop, so each chunk is fetched with ``anyio.from_thread.run``.
"""

from __future__ import annotations

from collections.abc import AsyncIterator, Iterator

import anyio.from_thread
from fastapi import Request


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
