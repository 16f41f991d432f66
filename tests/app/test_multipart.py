"""The one multipart reader the upload, import and predict endpoints share."""

from __future__ import annotations

import asyncio
import os
from collections.abc import AsyncIterator

import pytest

from app.multipart import BodyRefused, MultipartReader, PartHeaders, boundary_of, media_type
from tests.app.helpers import BOUNDARY, multipart


class Collect:
    def __init__(self, headers: PartHeaders, into: list[tuple[PartHeaders, bytes]]) -> None:
        self.headers, self.into, self.buffer = headers, into, bytearray()

    def data(self, chunk: memoryview) -> None:
        self.buffer += chunk

    def end(self) -> None:
        self.into.append((self.headers, bytes(self.buffer)))


def read(body: bytes, piece: int, max_bytes: int = 10**9) -> list[tuple[PartHeaders, bytes]]:
    parts: list[tuple[PartHeaders, bytes]] = []

    def on_part(headers: PartHeaders) -> Collect | None:
        return None if headers.name == "skipped" else Collect(headers, parts)

    async def chunks() -> AsyncIterator[bytes]:
        for start in range(0, len(body), piece):
            yield body[start : start + piece]

    asyncio.run(MultipartReader(BOUNDARY.encode(), on_part, max_bytes=max_bytes).read(chunks()))
    return parts


@pytest.mark.parametrize("piece", [1, 7, 4096, 10**9])
def test_every_part_arrives_whole_however_the_body_is_cut(piece: int) -> None:
    data = os.urandom(20_000) + b"\r\n--" + BOUNDARY.encode()[:-1]  # a near-boundary inside
    long_name = "x" * 5000 + ".jpg"  # a long header line is no reason to refuse the body
    body = multipart(
        [("files", "a.jpg", data), ("skipped", "b", b"zzz"), ("files", long_name, b"")]
    )
    parts = read(body, piece)
    assert [(h.name, h.filename, h.is_file, d) for h, d in parts] == [
        ("files", "a.jpg", True, data),
        ("files", long_name, True, b""),
    ]


def test_refusals_name_their_status() -> None:
    body = multipart([("files", "a.jpg", b"x" * 1000)])
    with pytest.raises(BodyRefused) as too_big:
        read(body, 100, max_bytes=500)
    assert too_big.value.status == 413
    with pytest.raises(BodyRefused) as cut:
        read(body[:-10], 100)
    assert cut.value.status == 400 and "closing boundary" in cut.value.detail
    with pytest.raises(BodyRefused) as garbage:
        read(b"not multipart at all\r\n", 100)
    assert garbage.value.status == 400
    media, options = media_type("Multipart/Form-Data; boundary=abc")
    assert media == "multipart/form-data" and boundary_of(options) == b"abc"
    with pytest.raises(BodyRefused) as no_boundary:
        boundary_of(media_type("multipart/form-data")[1])
    assert no_boundary.value.status == 400
