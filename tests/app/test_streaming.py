"""Slow uploads cannot take the API down: a body streaming in holds no database
connection, each user (and the whole process) may stream only a few at once, and a
body that all but stops is cut off with 408, keeping the files it delivered (finding:
42 uploads sending a byte a second held every pooled connection, so every other
request answered 503 after 10 s and the job reaper failed)."""

from __future__ import annotations

import asyncio
import io
import re
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import httpx
import pytest
from fastapi import FastAPI
from PIL import Image as PILImage

from app.config import Settings
from app.errors import ProblemError
from app.main import create_app
from app.opencounts import RedisCounts, redis_client
from app.streaming import UploadSlots, upload_slots
from tests.app.conftest import new_user
from tests.app.helpers import BOUNDARY, jpeg_bytes, multipart
from tests.app.live import live_server

TRICKLES = 50
DECLARED_BYTES = 10 * 1024 * 1024


@dataclass
class Live:
    app: FastAPI
    base: str
    tokens: dict[str, dict[str, str]]

    @property
    def port(self) -> int:
        return int(urlsplit(self.base).port or 0)


@pytest.fixture
def live(request: pytest.FixtureRequest, settings: Settings) -> Iterator[Live]:
    """The app on a real uvicorn with the settings changed as the test's indirect
    parameter says (``_with``), and tokens for three users."""
    app = create_app(settings.model_copy(update=getattr(request, "param", {})))
    tokens = {name: new_user(app, f"{name}@example.org")[1] for name in ("mallory", "ann", "bob")}
    try:
        with live_server(app) as base:
            yield Live(app=app, base=base, tokens=tokens)
    finally:
        app.state.engine.dispose()


def _with(**changes: Any) -> Any:
    """Run the test against an app with these settings changed."""
    return pytest.mark.parametrize("live", [changes], indirect=True, ids=[""])


# A body must bring at least 1,000 bytes in each second spent waiting for it.
_STALL_AFTER_1_S = {"upload_stall_timeout_s": 1.0, "upload_min_bytes_per_s": 1000}


class Trickle:
    """One upload sent over a raw socket: its headers and a first part, then a byte
    every ``interval`` seconds (or nothing at all) while reading for the answer."""

    def __init__(self, live: Live, path: str, headers: dict[str, str], first: bytes) -> None:
        self.live = live
        self.path = path
        self.headers = headers
        self.first = first
        self.status: int | None = None
        self.response = b""
        self.sent_head = False
        self._writer: asyncio.StreamWriter | None = None

    async def run(self, interval: float | None, stop: asyncio.Event) -> None:
        reader, writer = await asyncio.open_connection("127.0.0.1", self.live.port)
        self._writer = writer
        head = [
            f"POST {self.path} HTTP/1.1",
            "Host: 127.0.0.1",
            f"Content-Type: multipart/form-data; boundary={BOUNDARY}",
            f"Content-Length: {DECLARED_BYTES}",
            *(f"{k}: {v}" for k, v in self.headers.items()),
        ]
        writer.write(("\r\n".join(head) + "\r\n\r\n").encode() + self.first)
        await writer.drain()
        self.sent_head = True
        answer = asyncio.create_task(reader.read(65536))
        try:
            while not stop.is_set() and not answer.done():
                await asyncio.wait({answer}, timeout=interval or 0.2)
                if interval is not None and not answer.done():
                    writer.write(b"x")
                    await writer.drain()
        except ConnectionError:
            pass  # the server answered and closed while a byte was on its way
        if answer.done() and not answer.cancelled():
            self.response = answer.result()
            self.status = int(self.response.split(b" ", 2)[1]) if self.response else None
        else:
            answer.cancel()
        self.close()

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()


def _first_part(name: str = "files", filename: str = "slow.jpg") -> bytes:
    """A part's headers and a few bytes, with no end: the rest trickles."""
    return (
        f'--{BOUNDARY}\r\nContent-Disposition: form-data; name="{name}"; '
        f'filename="{filename}"\r\nContent-Type: image/jpeg\r\n\r\n'
    ).encode() + b"\xff\xd8\xff"


async def _project(client: httpx.AsyncClient, headers: dict[str, str]) -> int:
    response = await client.post("/api/v1/projects", json={"name": "Survey"}, headers=headers)
    assert response.status_code == 201, response.text
    return int(response.json()["id"])


def _upload_files(photo: bytes) -> list[tuple[str, tuple[str, bytes, str]]]:
    return [("files", ("ok.jpg", photo, "image/jpeg"))]


@_with(uploads_per_user=TRICKLES + 10, uploads_max_concurrent=TRICKLES + 10)
@pytest.mark.parametrize(
    ("route", "field", "filename"), [("images", "files", "slow.jpg"), ("imports", "file", "a.zip")]
)
def test_fifty_trickling_uploads_leave_other_users_answered_within_a_second(
    live: Live, route: str, field: str, filename: str
) -> None:
    # Caps above the trickles, and the default pool (10 + 30 overflow, fewer than the
    # trickles): only uploads holding no connection leave room for anyone else.
    async def scenario() -> None:
        limits = httpx.Limits(max_connections=20, max_keepalive_connections=5)
        async with httpx.AsyncClient(base_url=live.base, timeout=30, limits=limits) as client:
            mallory, ann = live.tokens["mallory"], live.tokens["ann"]
            theirs = await _project(client, mallory)
            ours = await _project(client, ann)
            stop = asyncio.Event()
            trickles = [
                Trickle(
                    live,
                    f"/api/v1/projects/{theirs}/{route}",
                    mallory,
                    _first_part(field, filename),
                )
                for _ in range(TRICKLES)
            ]
            tasks = [asyncio.create_task(t.run(0.5, stop)) for t in trickles]
            # Every trickle is sending its body before the clock starts.
            deadline = time.monotonic() + 20
            while not all(t.sent_head for t in trickles):
                assert time.monotonic() < deadline
                await asyncio.sleep(0.05)
            await asyncio.sleep(1.0)
            slowest = 0.0
            checked_out = 0
            for n in range(12):
                started = time.monotonic()
                listing = await client.get(f"/api/v1/projects/{ours}/images", headers=ann)
                me = await client.get("/api/v1/auth/me", headers=ann)
                assert listing.status_code == 200 and me.status_code == 200, listing.text
                if n % 4 == 0:
                    upload = await client.post(
                        f"/api/v1/projects/{ours}/images",
                        files=_upload_files(jpeg_bytes(colour=(n, 90, 40))),
                        headers=ann,
                    )
                    assert upload.status_code == 200, upload.text
                    assert upload.json()["files"][0]["status"] == "stored"
                slowest = max(slowest, time.monotonic() - started)
                checked_out = max(checked_out, live.app.state.engine.pool.checkedout())
                await asyncio.sleep(0.2)
            assert not any(t.done() for t in tasks), [t.status for t in trickles]
            stop.set()
            await asyncio.gather(*tasks)
            assert slowest < 1.0, f"another user waited {slowest:.2f} s"
            # The trickles hold no connection: at most the probe's own and a moment's.
            assert checked_out <= 3

    asyncio.run(scenario())


@_with(uploads_per_user=2, uploads_max_concurrent=3)
def test_uploads_in_progress_are_capped_per_user_and_in_all(live: Live) -> None:
    async def scenario() -> None:
        async with httpx.AsyncClient(base_url=live.base, timeout=30) as client:
            mallory, ann, bob = (live.tokens[n] for n in ("mallory", "ann", "bob"))
            pid = await _project(client, mallory)
            for email in ("ann@example.org", "bob@example.org"):
                added = await client.post(
                    f"/api/v1/projects/{pid}/members",
                    json={"email": email, "role": "annotator"},
                    headers=mallory,
                )
                assert added.status_code == 201, added.text
            images = f"/api/v1/projects/{pid}/images"
            stop = asyncio.Event()
            held = [Trickle(live, images, mallory, _first_part()) for _ in range(2)]
            tasks = [asyncio.create_task(t.run(0.2, stop)) for t in held]
            while upload_slots(live.app).in_flight < 2:
                await asyncio.sleep(0.05)
            # A third from the same user, as an upload or as an import: 429.
            photo = jpeg_bytes()
            third = await client.post(images, files=_upload_files(photo), headers=mallory)
            imported = await client.post(
                f"/api/v1/projects/{pid}/imports",
                content=b"PK",
                headers={**mallory, "Content-Type": "application/zip"},
            )
            for refused in (third, imported):
                assert refused.status_code == 429, refused.text
                assert refused.headers["retry-after"] == "5"
                assert "uploads or imports in progress" in refused.json()["detail"]
                assert refused.headers["content-security-policy"]
            # Another user takes the last slot; a third user finds the server full.
            ann_trickle = Trickle(live, images, ann, _first_part())
            tasks.append(asyncio.create_task(ann_trickle.run(0.2, stop)))
            while upload_slots(live.app).in_flight < 3:
                await asyncio.sleep(0.05)
            full = await client.post(images, files=_upload_files(photo), headers=bob)
            assert full.status_code == 503, full.text
            assert full.headers["retry-after"] == "5"
            assert "maximum of 3 uploads" in full.json()["detail"]
            # A refusal stores nothing; the trickles are still streaming.
            listing = await client.get(images, headers=bob)
            assert listing.json()["items"] == []
            assert not any(t.done() for t in tasks)
            # Uploads that end give their slots back (a client that goes, too).
            stop.set()
            await asyncio.gather(*tasks)
            deadline = time.monotonic() + 10
            while upload_slots(live.app).in_flight and time.monotonic() < deadline:
                await asyncio.sleep(0.05)
            assert upload_slots(live.app).in_flight == 0
            again = await client.post(images, files=_upload_files(photo), headers=bob)
            assert again.status_code == 200, again.text

    asyncio.run(scenario())


@_with(**_STALL_AFTER_1_S)
@pytest.mark.parametrize("interval", [0.1, None], ids=["byte-a-tenth-second", "silent"])
def test_a_stalled_upload_is_cut_off_and_keeps_the_files_it_delivered(
    live: Live, interval: float | None
) -> None:
    async def scenario() -> None:
        async with httpx.AsyncClient(base_url=live.base, timeout=30) as client:
            ann = live.tokens["ann"]
            pid = await _project(client, ann)
            whole = multipart([("files", "whole.jpg", jpeg_bytes())])
            whole = whole.removesuffix(f"--{BOUNDARY}--\r\n".encode())
            trickle = Trickle(live, f"/api/v1/projects/{pid}/images", ann, whole + _first_part())
            started = time.monotonic()
            await asyncio.wait_for(trickle.run(interval, asyncio.Event()), timeout=20)
            took = time.monotonic() - started
            assert trickle.status == 408, trickle.response[:500]
            head, _, body = trickle.response.partition(b"\r\n\r\n")
            assert b"connection: close" in head.lower()
            assert b"the upload stalled" in body and b"whole.jpg" in body
            assert took < 5
            listing = await client.get(f"/api/v1/projects/{pid}/images", headers=ann)
            assert [i["original_filename"] for i in listing.json()["items"]] == ["whole.jpg"]
            assert upload_slots(live.app).in_flight == 0

    asyncio.run(scenario())


@_with(**_STALL_AFTER_1_S)
def test_a_stalled_import_is_cut_off(live: Live) -> None:
    async def scenario() -> None:
        async with httpx.AsyncClient(base_url=live.base, timeout=30) as client:
            ann = live.tokens["ann"]
            pid = await _project(client, ann)
            trickle = Trickle(
                live, f"/api/v1/projects/{pid}/imports", ann, _first_part("file", "a.zip")
            )
            await asyncio.wait_for(trickle.run(0.1, asyncio.Event()), timeout=20)
            assert trickle.status == 408, trickle.response[:500]
            assert upload_slots(live.app).in_flight == 0

    asyncio.run(scenario())


@_with(**_STALL_AFTER_1_S)
def test_a_slow_but_steady_upload_is_not_cut_off(live: Live) -> None:
    # 1,500 bytes a second, above the minimum of 1,000: it arrives in full.
    async def scenario() -> None:
        async with httpx.AsyncClient(base_url=live.base, timeout=30) as client:
            ann = live.tokens["ann"]
            pid = await _project(client, ann)
            noise = PILImage.effect_noise((64, 48), 60).convert("RGB")
            photo = io.BytesIO()
            noise.save(photo, format="JPEG", quality=95)
            body = multipart([("files", "steady.jpg", photo.getvalue())])
            assert len(body) > 3000  # more than three windows at 1,500 bytes a second

            async def steady() -> Any:
                for start in range(0, len(body), 150):
                    yield body[start : start + 150]
                    await asyncio.sleep(0.1)

            started = time.monotonic()
            response = await client.post(
                f"/api/v1/projects/{pid}/images",
                content=steady(),
                headers={
                    **ann,
                    "Content-Type": f"multipart/form-data; boundary={BOUNDARY}",
                    "Content-Length": str(len(body)),
                },
            )
            assert response.status_code == 200, response.text
            assert response.json()["files"][0]["status"] == "stored"
            assert time.monotonic() - started > 2.0

    asyncio.run(scenario())


def test_the_default_caps_leave_room_for_the_web_uis_own_uploads() -> None:
    # The upload screen sends UPLOADS_IN_FLIGHT batches at once; a person may have two
    # screens uploading (one in the background), and a lab a few people at once.
    script = (Path(__file__).parents[2] / "frontend" / "js" / "upload.js").read_text()
    found = re.search(r"const UPLOADS_IN_FLIGHT = (\d+);", script)
    assert found is not None
    in_flight = int(found.group(1))
    defaults = Settings()
    assert defaults.uploads_per_user >= 2 * in_flight
    assert defaults.uploads_max_concurrent >= 4 * defaults.uploads_per_user


@pytest.mark.redis
def test_two_processes_share_each_users_upload_cap(redis_url: str) -> None:
    """Slots of two API processes (two counters on one Redis): one user's cap holds for
    both and answers 429 as before; the total stays each process's own (503)."""
    cap = f"uploads-test-{time.monotonic_ns()}"
    one, two = (UploadSlots(2, 3, RedisCounts(redis_client(redis_url), cap)) for _ in range(2))
    held = [one.reserve(1), two.reserve(1)]
    try:
        with pytest.raises(ProblemError) as refused:
            one.reserve(1)
        assert refused.value.status == 429
        assert "you already have 2 uploads or imports in progress" in refused.value.detail
        held += [one.reserve(2), one.reserve(3)]
        with pytest.raises(ProblemError) as refused:
            one.reserve(4)  # this process receives its 3
        assert refused.value.status == 503
        held.append(two.reserve(4))  # the other process has room
        held[0]()
        held.append(two.reserve(1))
        assert (one.in_flight, two.in_flight) == (2, 3)
    finally:
        for release in held:
            release()
