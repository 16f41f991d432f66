"""Open job event streams hold no database connection, and each user may hold only a
few (finding: about 15 open streams exhausted the pool and every other request failed
with 500 after 30 s)."""

from __future__ import annotations

import asyncio
import time

import httpx

from app.config import Settings
from app.main import create_app
from tests.app.conftest import new_user
from tests.app.live import live_server

STREAMS = 24


async def _open_streams(
    client: httpx.AsyncClient, url: str, headers: dict[str, str], count: int
) -> list[httpx.Response]:
    async def one() -> httpx.Response:
        request = client.build_request("GET", url, headers=headers)
        response = await client.send(request, stream=True)
        if response.status_code == 200:
            # Wait for the first bytes; the iterator stays referenced so that it is not
            # collected (which would close the stream).
            chunks = response.aiter_raw()
            response.extensions["chunks"] = chunks
            await chunks.__anext__()
        return response

    return list(await asyncio.gather(*(one() for _ in range(count))))


def test_open_streams_leave_the_pool_free_and_are_capped(settings: Settings) -> None:
    # A pool far smaller than the number of streams: any stream holding a connection
    # would starve the requests below.
    app = create_app(
        settings.model_copy(
            update={
                "db_pool_size": 2,
                "db_max_overflow": 0,
                "db_pool_timeout_s": 3.0,
                "event_streams_per_user": STREAMS,
            }
        )
    )
    _, owner = new_user(app, "owner@example.org")
    _, other = new_user(app, "other@example.org")

    async def scenario(base: str) -> None:
        limits = httpx.Limits(max_connections=200, max_keepalive_connections=0)
        async with httpx.AsyncClient(base_url=base, timeout=30, limits=limits) as client:
            project = await client.post("/api/v1/projects", json={"name": "S"}, headers=owner)
            assert project.status_code == 201, project.text
            pid = project.json()["id"]
            events = f"/api/v1/projects/{pid}/jobs/events?timeout=30"
            streams = await _open_streams(client, events, owner, STREAMS)
            assert [s.status_code for s in streams] == [200] * STREAMS
            started = time.monotonic()
            listing = await client.get(f"/api/v1/projects/{pid}/images", headers=owner)
            me = await client.get("/api/v1/auth/me", headers=owner)
            assert listing.status_code == 200 and me.status_code == 200
            assert time.monotonic() - started < 2.0
            # The streams wait without a connection checked out (the feed's own poll
            # takes one for a moment at most).
            assert app.state.engine.pool.checkedout() <= 1
            # One more from the same user is refused; another user still gets one.
            extra = await client.get(events, headers=owner)
            assert extra.status_code == 429
            assert int(extra.headers["retry-after"]) >= 1
            assert extra.headers["content-type"].startswith("application/problem+json")
            (theirs,) = await _open_streams(client, events, other, 1)
            # Not a member: 404 as ever, and counted for nobody.
            assert theirs.status_code == 404
            for stream in streams:
                await stream.aclose()
            # Closed streams give their places back.
            deadline = time.monotonic() + 10
            while app.state.job_events.open_streams(1) and time.monotonic() < deadline:
                await asyncio.sleep(0.1)
            assert app.state.job_events.open_streams(1) == 0
            (again,) = await _open_streams(client, events, owner, 1)
            assert again.status_code == 200
            await again.aclose()

    try:
        with live_server(app) as base:
            asyncio.run(scenario(base))
    finally:
        app.state.engine.dispose()
