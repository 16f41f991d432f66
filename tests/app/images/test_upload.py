"""Streamed multipart upload: per-file outcomes, hostile files, limits, metadata CSV."""

from __future__ import annotations

import asyncio
import io
import json
import threading
import time
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image as PILImage
from sqlalchemy import func, select

from app.config import Settings
from app.images import upload
from app.images.models import Image
from app.main import create_app
from tests.app.conftest import Api, assert_problem
from tests.app.helpers import (
    BOUNDARY,
    jpeg_bytes,
    multipart,
    multipart_headers,
    png_bytes,
    png_header_claiming,
)


def _storage_bytes(api: Api) -> int:
    root = Path(api.app.state.settings.storage_dir)
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file()) if root.exists() else 0


def test_many_files_each_answered(api: Api, sample_photo: Path) -> None:
    ann = api.user("ann@example.org")
    pid = api.project(ann)["id"]
    photo = sample_photo.read_bytes()
    truncated = photo[: len(photo) // 2]
    body = multipart(
        [
            ("files", "luderick.jpg", photo),
            ("files", "copy-of-luderick.jpg", photo),
            ("files", "notes.jpg", b"just some text, not a photo\n" * 10),
            ("files", "truncated.jpg", truncated),
            ("files", "empty.jpg", b""),
            ("files", "bomb.png", png_header_claiming(100_000, 100_000)),
            ("files", b"../../etc/pass\x00wd.png", png_bytes()),
            ("files", "too-big.jpg", b"\xff\xd8\xff" + b"\x00" * (3 * 1024 * 1024)),
        ]
    )
    response = api.client.post(
        f"/api/v1/projects/{pid}/images", content=body, headers=multipart_headers(ann)
    )
    assert response.status_code == 200, response.text
    files = response.json()["files"]
    assert [f["index"] for f in files] == list(range(8))
    by_name = {f["filename"]: f for f in files}
    assert by_name["luderick.jpg"]["status"] == "stored"
    assert by_name["copy-of-luderick.jpg"]["status"] == "duplicate"
    assert by_name["copy-of-luderick.jpg"]["image_id"] == by_name["luderick.jpg"]["image_id"]
    assert by_name["notes.jpg"]["status"] == "rejected"
    assert "not an image" in by_name["notes.jpg"]["reason"]
    assert by_name["truncated.jpg"]["status"] == "rejected"
    assert (
        "truncated" in by_name["truncated.jpg"]["reason"]
        or "corrupt" in by_name["truncated.jpg"]["reason"]
    )
    assert (
        by_name["empty.jpg"]["status"] == "rejected" and "empty" in by_name["empty.jpg"]["reason"]
    )
    assert by_name["bomb.png"]["status"] == "rejected" and "pixels" in by_name["bomb.png"]["reason"]
    # The path is dropped and the NUL removed: only a plain file name is kept.
    assert by_name["passwd.png"]["status"] == "stored"
    assert (
        by_name["too-big.jpg"]["status"] == "rejected"
        and "too large" in by_name["too-big.jpg"]["reason"]
    )

    image = api.client.get(
        f"/api/v1/images/{by_name['luderick.jpg']['image_id']}", headers=ann
    ).json()
    assert (image["width"], image["height"], image["mime"]) == (904, 470, "image/jpeg")
    assert image["size_bytes"] == len(photo) and image["original_filename"] == "luderick.jpg"
    listed = api.client.get(f"/api/v1/projects/{pid}/images", headers=ann).json()["items"]
    assert sorted(i["original_filename"] for i in listed) == ["luderick.jpg", "passwd.png"]
    # Rejected files left nothing behind: just the two stored originals.
    assert _storage_bytes(api) == len(photo) + len(png_bytes())


def test_reupload_is_duplicate_and_same_file_in_two_projects_is_stored_once(api: Api) -> None:
    ann = api.user("ann@example.org")
    first = api.project(ann)["id"]
    second = api.project(ann, name="Second")["id"]
    data = jpeg_bytes()
    for pid, expected in [(first, "stored"), (first, "duplicate"), (second, "stored")]:
        out = api.client.post(
            f"/api/v1/projects/{pid}/images",
            files=[("files", ("a.jpg", data, "image/jpeg"))],
            headers=ann,
        )
        assert out.json()["files"][0]["status"] == expected
    assert _storage_bytes(api) == len(data)


@pytest.mark.parametrize(
    ("sent", "folder"),
    [
        ("img.jpg", None),
        ("survey/site-a/img.jpg", "survey/site-a"),
        ("./a//b/./c.png", "a/b"),
        ("../../etc/passwd.png", "etc"),
        ("dive\\day 2\\img.jpg", "dive/day 2"),
        ("\x00/\x1bx/y.png", "x"),
        ("a" * 300 + "/b/c.jpg", ("a" * 300 + "/b")[-255:]),
    ],
)
def test_folder_of_a_sent_path(sent: str, folder: str | None) -> None:
    assert upload.sanitise_folder(sent) == folder


def test_same_named_files_from_two_folders_keep_their_folders(api: Api) -> None:
    ann = api.user("ann@example.org")
    pid = api.project(ann)["id"]
    sent = [
        ("survey/site-a/img_0019.jpg", jpeg_bytes(colour=(10, 90, 40))),
        ("survey/site-b/img_0019.jpg", jpeg_bytes(colour=(90, 10, 40))),
        ("loose.jpg", jpeg_bytes(colour=(40, 40, 90))),
        # A hostile path: nothing climbs out of the tree.
        ("../../etc/../x.jpg", jpeg_bytes(colour=(1, 2, 3))),
    ]
    out = api.client.post(
        f"/api/v1/projects/{pid}/images",
        files=[("files", (name, data, "image/jpeg")) for name, data in sent],
        headers=ann,
    )
    assert [f["status"] for f in out.json()["files"]] == ["stored"] * len(sent)
    images = api.client.get(f"/api/v1/projects/{pid}/images", headers=ann).json()["items"]
    by_id = {i["id"]: i for i in images}
    got = [by_id[f["image_id"]] for f in out.json()["files"]]
    assert [(i["folder"], i["original_filename"]) for i in got] == [
        ("survey/site-a", "img_0019.jpg"),
        ("survey/site-b", "img_0019.jpg"),
        (None, "loose.jpg"),
        ("etc", "x.jpg"),
    ]


def test_metadata_the_csv_module_cannot_read_is_a_problem_not_a_500(api: Api) -> None:
    """A lone carriage return splits a line as any newline does; a field past the csv
    module's size limit refuses the CSV with a reason, and the files are still stored."""
    ann = api.user("ann@example.org")
    pid = api.project(ann)["id"]
    photo = ("files", ("a.jpg", jpeg_bytes(colour=(9, 9, 9)), "image/jpeg"))
    lone_cr = b"filename,site\ra.jpg,Moreton Bay\r"
    out = api.client.post(
        f"/api/v1/projects/{pid}/images",
        files=[photo, ("metadata", ("meta.csv", lone_cr, "text/csv"))],
        headers=ann,
    )
    assert out.status_code == 200, out.text
    assert out.json()["metadata"]["matched"] == 1
    huge = b"filename,site\nb.jpg," + b"x" * 200_000 + b"\n"
    out = api.client.post(
        f"/api/v1/projects/{pid}/images",
        files=[
            ("files", ("b.jpg", jpeg_bytes(colour=(8, 8, 8)), "image/jpeg")),
            ("metadata", ("meta.csv", huge, "text/csv")),
        ],
        headers=ann,
    )
    assert out.status_code == 200, out.text
    assert out.json()["files"][0]["status"] == "stored"
    report = out.json()["metadata"]
    assert report["matched"] == 0 and "not a CSV" in report["problems"][0]["problem"]


def test_metadata_csv_matched_by_filename_with_row_problems(api: Api) -> None:
    ann = api.user("ann@example.org")
    pid = api.project(ann)["id"]
    csv = (
        b"filename,site,latitude,longitude,depth,taken_at,colour\n"
        b"a.jpg,Moreton Bay,-27.45,153.2,2.5,2024-03-01T10:00:00Z,x\n"
        b"b.jpg,Site B,95,153,1,2024-03-01,x\n"
        b"c.jpg,Site C,-27,153,1,yesterday,x\n"
        b"missing.jpg,Nowhere,1,1,1,,x\n"
        b"a.jpg,Again,1,1,1,,x\n"
    )
    files = [
        ("files", ("a.jpg", jpeg_bytes(colour=(1, 2, 3)), "image/jpeg")),
        ("files", ("b.jpg", jpeg_bytes(colour=(4, 5, 6)), "image/jpeg")),
        ("files", ("c.jpg", jpeg_bytes(colour=(7, 8, 9)), "image/jpeg")),
        ("metadata", ("meta.csv", csv, "text/csv")),
    ]
    out = api.client.post(f"/api/v1/projects/{pid}/images", files=files, headers=ann)
    assert out.status_code == 200, out.text
    report = out.json()["metadata"]
    assert report["rows"] == 5 and report["matched"] == 1
    problems = {(p["line"], p["filename"]): p["problem"] for p in report["problems"]}
    assert "colour" in problems[(1, None)]
    assert "latitude" in problems[(3, "b.jpg")]
    assert "taken_at" in problems[(4, "c.jpg")]
    assert "no image" in problems[(5, "missing.jpg")]
    assert "more than once" in problems[(6, "a.jpg")]
    a = next(f for f in out.json()["files"] if f["filename"] == "a.jpg")
    image = api.client.get(f"/api/v1/images/{a['image_id']}", headers=ann).json()
    assert image["site"] == "Moreton Bay" and image["latitude"] == -27.45
    assert image["longitude"] == 153.2 and image["depth"] == 2.5
    assert image["taken_at"].startswith("2024-03-01T10:00:00")
    # A CSV alone later updates images uploaded earlier.
    later = api.client.post(
        f"/api/v1/projects/{pid}/images",
        files=[("metadata", ("m.csv", b"filename,site\nb.jpg,Late site\n", "text/csv"))],
        headers=ann,
    )
    assert later.json()["metadata"]["matched"] == 1 and later.json()["files"] == []
    sites = api.client.get(f"/api/v1/projects/{pid}/images?site=Late%20site", headers=ann).json()
    assert [i["original_filename"] for i in sites["items"]] == ["b.jpg"]


def test_wrong_content_types_and_malformed_bodies(api: Api) -> None:
    ann = api.user("ann@example.org")
    pid = api.project(ann)["id"]
    url = f"/api/v1/projects/{pid}/images"
    assert_problem(api.client.post(url, json={"files": []}, headers=ann), 415)
    assert_problem(
        api.client.post(url, content=b"x", headers={**ann, "Content-Type": "image/jpeg"}), 415
    )
    no_boundary = {**ann, "Content-Type": "multipart/form-data"}
    assert_problem(api.client.post(url, content=b"x", headers=no_boundary), 400)
    unterminated = multipart([("files", "a.jpg", jpeg_bytes())])[:-40]
    assert_problem(api.client.post(url, content=unterminated, headers=multipart_headers(ann)), 400)
    garbage = api.client.post(url, content=b"\x00" * 1000, headers=multipart_headers(ann))
    assert_problem(garbage, 400)
    declared = {**multipart_headers(ann), "Content-Length": str(10**12)}
    assert_problem(api.client.post(url, content=b"", headers=declared), 413)


def test_two_gigabyte_upload_is_cut_off_without_filling_the_disk(api: Api) -> None:
    """A 2 GB body streamed with no Content-Length: 413 once past the request limit,
    long before the client has sent it all, and storage keeps nothing of it."""
    ann = api.user("ann@example.org")
    pid = api.project(ann)["id"]
    total = 2 * 1024**3
    chunk = b"\x00" * (1024 * 1024)
    sent = 0

    async def body() -> AsyncIterator[bytes]:
        nonlocal sent
        head = (
            f'--{BOUNDARY}\r\nContent-Disposition: form-data; name="files"; '
            'filename="huge.jpg"\r\nContent-Type: image/jpeg\r\n\r\n'
        ).encode() + b"\xff\xd8\xff"
        yield head
        while sent < total:
            sent += len(chunk)
            yield chunk
        yield f"\r\n--{BOUNDARY}--\r\n".encode()

    async def run() -> httpx.Response:
        transport = httpx.ASGITransport(app=api.app)
        async with httpx.AsyncClient(transport=transport, base_url="http://test") as client:
            return await client.post(
                f"/api/v1/projects/{pid}/images", content=body(), headers=multipart_headers(ann)
            )

    started = time.monotonic()
    response = asyncio.run(run())
    elapsed = time.monotonic() - started
    problem = assert_problem(response, 413)
    assert "limit" in problem["detail"]
    limit = api.app.state.settings.max_request_bytes
    assert sent <= limit + 2 * len(chunk)  # stopped reading at the limit
    assert elapsed < 30
    assert _storage_bytes(api) == 0
    assert api.client.get(f"/api/v1/projects/{pid}/images", headers=ann).json()["items"] == []


def test_oversized_part_headers_and_odd_parts(api: Api) -> None:
    ann = api.user("ann@example.org")
    pid = api.project(ann)["id"]
    url = f"/api/v1/projects/{pid}/images"
    # A long file name is cut to 255 characters; only a header past 64 KiB is refused.
    long_name = multipart([("files", "a" * 10_000 + ".jpg", jpeg_bytes())])
    stored = api.client.post(url, content=long_name, headers=multipart_headers(ann))
    assert stored.status_code == 200 and len(stored.json()["files"][0]["filename"]) <= 255
    huge = multipart([("files", "a" * 70_000 + ".jpg", jpeg_bytes())])
    assert_problem(api.client.post(url, content=huge, headers=multipart_headers(ann)), 400)
    # Plain form fields are ignored; a file part with an empty name is "unnamed" and empty.
    body = (
        f'--{BOUNDARY}\r\nContent-Disposition: form-data; name="note"\r\n\r\nhello\r\n'
        f'--{BOUNDARY}\r\nContent-Disposition: form-data; name="files"; filename=""\r\n'
        f"Content-Type: application/octet-stream\r\n\r\n\r\n--{BOUNDARY}--\r\n"
    ).encode()
    out = api.client.post(url, content=body, headers=multipart_headers(ann))
    assert out.status_code == 200, out.text
    (only,) = out.json()["files"]
    assert only["filename"] == "unnamed" and only["status"] == "rejected"


def test_files_are_finished_in_order_while_the_next_ones_stream(api: Api) -> None:
    """More files than the finisher keeps in flight, duplicates within the request, a
    JPEG with random bytes in its image data and one with a trailer after its end."""
    ann = api.user("ann@example.org")
    pid = api.project(ann)["id"]
    photos = [jpeg_bytes(96, 64, (i * 9 % 256, 80, 200 - i * 5)) for i in range(20)]
    damaged = bytearray(jpeg_bytes(640, 480, (30, 140, 70)))
    damaged[len(damaged) // 2 : len(damaged) // 2 + 256] = bytes(range(256))
    with_trailer = jpeg_bytes(80, 60, (200, 10, 10)) + b"maker notes after the image" * 4
    parts = [("files", f"p{i:02d}.jpg", data) for i, data in enumerate(photos)]
    parts += [
        ("files", "p03-again.jpg", photos[3]),
        ("files", "damaged.jpg", bytes(damaged)),
        ("files", "trailer.jpg", with_trailer),
    ]
    response = api.client.post(
        f"/api/v1/projects/{pid}/images", content=multipart(parts), headers=multipart_headers(ann)
    )
    assert response.status_code == 200, response.text
    files = response.json()["files"]
    assert [f["index"] for f in files] == list(range(23))
    assert [f["filename"] for f in files[:20]] == [f"p{i:02d}.jpg" for i in range(20)]
    assert all(f["status"] == "stored" for f in files[:20])
    assert files[20]["status"] == "duplicate" and files[20]["image_id"] == files[3]["image_id"]
    assert files[21]["status"] == "rejected" and "unexpected marker" in files[21]["reason"]
    assert files[22]["status"] == "stored"
    image = api.client.get(f"/api/v1/images/{files[22]['image_id']}", headers=ann).json()
    assert (image["width"], image["height"]) == (80, 60)


def test_files_received_before_an_abort_are_kept_and_listed(api: Api) -> None:
    """The body breaks off inside the fourth file: the first three stay stored."""
    ann = api.user("ann@example.org")
    pid = api.project(ann)["id"]
    photos = [jpeg_bytes(64, 48, (i * 40, 90, 90)) for i in range(4)]
    body = multipart([("files", f"kept{i}.jpg", data) for i, data in enumerate(photos)])
    cut = body[: body.rindex(photos[3]) + len(photos[3]) // 2]
    response = api.client.post(
        f"/api/v1/projects/{pid}/images", content=cut, headers=multipart_headers(ann)
    )
    problem = assert_problem(response, 400)
    assert "closing boundary" in problem["detail"]
    stored = [f["filename"] for f in problem["files"] if f["status"] == "stored"]
    assert stored == ["kept0.jpg", "kept1.jpg", "kept2.jpg"]
    listed = api.client.get(f"/api/v1/projects/{pid}/images", headers=ann).json()["items"]
    assert sorted(i["original_filename"] for i in listed) == stored


def _noisy_jpeg(width: int, height: int, seed: int) -> bytes:
    pixels = np.random.default_rng(seed).integers(0, 256, (height, width, 3), dtype=np.uint8)
    out = io.BytesIO()
    PILImage.fromarray(pixels).save(out, "JPEG", quality=90)
    return out.getvalue()


def test_large_files_stream_to_storage_and_refused_ones_leave_nothing(
    api: Api, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Files past the in-memory spool limit go to a storage writer as they arrive;
    either way a stored file is byte for byte what was sent, and a file its check
    refuses never reaches the store (nor stays in its temporary folder)."""
    monkeypatch.setattr(upload, "SPOOL_BYTES", 16 * 1024)
    ann = api.user("ann@example.org")
    pid = api.project(ann)["id"]
    large = _noisy_jpeg(320, 240, seed=1)
    small = jpeg_bytes(32, 24, (200, 30, 30))
    assert len(large) > 16 * 1024 > len(small)
    damaged = bytearray(_noisy_jpeg(300, 200, seed=2))
    damaged[len(damaged) // 2 : len(damaged) // 2 + 256] = bytes(range(256))
    parts = [
        ("files", "large.jpg", large),
        ("files", "small.jpg", small),
        ("files", "damaged-large.jpg", bytes(damaged)),
        ("files", "cut-large.jpg", large[: len(large) * 2 // 3]),
    ]
    response = api.client.post(
        f"/api/v1/projects/{pid}/images", content=multipart(parts), headers=multipart_headers(ann)
    )
    assert response.status_code == 200, response.text
    files = {f["filename"]: f for f in response.json()["files"]}
    assert [files[n]["status"] for n in ("large.jpg", "small.jpg")] == ["stored", "stored"]
    assert files["damaged-large.jpg"]["status"] == "rejected"
    assert "unexpected marker" in files["damaged-large.jpg"]["reason"]
    assert files["cut-large.jpg"]["status"] == "rejected"
    for name, data in (("large.jpg", large), ("small.jpg", small)):
        got = api.client.get(f"/api/v1/images/{files[name]['image_id']}/file", headers=ann)
        assert got.content == data
    assert _storage_bytes(api) == len(large) + len(small)


def test_client_gone_mid_upload_answers_and_keeps_the_files_before(api: Api) -> None:
    """The server is told the client disconnected inside the third file: the two
    received in full stay stored, the third leaves nothing behind."""
    ann = api.user("ann@example.org")
    pid = api.project(ann)["id"]
    photos = [jpeg_bytes(64, 48, (i * 60, 90, 90)) for i in range(3)]
    body = multipart([("files", f"f{i}.jpg", data) for i, data in enumerate(photos)])
    cut = body.rindex(photos[2]) + len(photos[2]) // 2
    messages: list[dict[str, Any]] = [
        {"type": "http.request", "body": body[:cut], "more_body": True},
        {"type": "http.disconnect"},
    ]
    sent: list[dict[str, Any]] = []

    async def receive() -> dict[str, Any]:
        if messages:
            return messages.pop(0)
        await asyncio.sleep(3600)  # nothing more ever arrives
        raise AssertionError("unreachable")

    async def send(message: dict[str, Any]) -> None:
        sent.append(message)

    headers = {**multipart_headers(ann), "content-length": str(len(body))}
    scope = {
        "type": "http",
        "asgi": {"version": "3.0"},
        "http_version": "1.1",
        "method": "POST",
        "scheme": "http",
        "path": f"/api/v1/projects/{pid}/images",
        "raw_path": f"/api/v1/projects/{pid}/images".encode(),
        "query_string": b"",
        "root_path": "",
        "headers": [(k.lower().encode(), v.encode()) for k, v in headers.items()],
        "client": ("127.0.0.1", 50000),
        "server": ("test", 80),
    }
    asyncio.run(asyncio.wait_for(api.app(scope, receive, send), timeout=30))
    start = next(m for m in sent if m["type"] == "http.response.start")
    assert start["status"] == 400
    problem = json.loads(
        b"".join(m.get("body", b"") for m in sent if m["type"] == "http.response.body")
    )
    assert "disconnected" in problem["detail"]
    assert [f["filename"] for f in problem["files"]] == ["f0.jpg", "f1.jpg"]
    listed = api.client.get(f"/api/v1/projects/{pid}/images", headers=ann).json()["items"]
    assert sorted(i["original_filename"] for i in listed) == ["f0.jpg", "f1.jpg"]
    assert _storage_bytes(api) == len(photos[0]) + len(photos[1])


def test_files_waiting_for_storage_do_not_hold_up_other_requests(
    api: Api, monkeypatch: pytest.MonkeyPatch
) -> None:
    """More files than may be in flight, the store stalled: the upload waits for its
    oldest file without blocking the event loop, so another request is answered
    meanwhile, and once the store moves again every file is stored."""
    ann = api.user("ann@example.org")
    pid = api.project(ann)["id"]
    monkeypatch.setattr(upload, "MAX_FILES_IN_FLIGHT", 1)
    storage = api.app.state.storage
    real = storage.put_checked
    storing, released = threading.Event(), threading.Event()

    def stalled(pieces: Any, check: Any, **kwargs: Any) -> Any:
        storing.set()
        released.wait(5)
        return real(pieces, check, **kwargs)

    monkeypatch.setattr(storage, "put_checked", stalled)
    photos = [jpeg_bytes(64, 48, (i * 60, 30, 90)) for i in range(4)]
    body = multipart([("files", f"w{i}.jpg", data) for i, data in enumerate(photos)])

    async def run() -> tuple[float, httpx.Response, httpx.Response]:
        transport = httpx.ASGITransport(app=api.app)
        async with httpx.AsyncClient(transport=transport, base_url="http://test") as client:
            uploading = asyncio.create_task(
                client.post(
                    f"/api/v1/projects/{pid}/images", content=body, headers=multipart_headers(ann)
                )
            )
            assert await asyncio.to_thread(storing.wait, 10)
            started = time.monotonic()
            other = await client.get(f"/api/v1/projects/{pid}/images", headers=ann)
            waited = time.monotonic() - started
            assert not uploading.done()
            released.set()
            return waited, other, await uploading

    waited, other, uploaded = asyncio.run(run())
    assert other.status_code == 200 and waited < 10
    assert uploaded.status_code == 200, uploaded.text
    assert [f["status"] for f in uploaded.json()["files"]] == ["stored"] * 4


def test_new_files_are_synced_before_any_row_names_them(
    api: Api, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The folder entries of a batch's new files are made durable in one storage sync,
    and only then are their rows committed (a crash in between leaves unnamed files,
    never a row without its file)."""
    ann = api.user("ann@example.org")
    pid = api.project(ann)["id"]
    photos = [jpeg_bytes(64, 48, (i * 40, 60, 200)) for i in range(5)]
    storage = api.app.state.storage
    real_sync = storage.sync
    syncs: list[tuple[set[str], int]] = []

    def watched_sync(keys: Any) -> None:
        keys = set(keys)
        with api.app.state.sessionmaker() as session:
            named = session.scalar(
                select(func.count()).select_from(Image).where(Image.sha256.in_(keys))
            )
        syncs.append((keys, int(named or 0)))
        real_sync(keys)

    monkeypatch.setattr(storage, "sync", watched_sync)
    body = multipart(
        [("files", f"s{i}.jpg", data) for i, data in enumerate(photos)]
        + [("files", "again.jpg", photos[0])]
    )
    response = api.client.post(
        f"/api/v1/projects/{pid}/images", content=body, headers=multipart_headers(ann)
    )
    assert response.status_code == 200, response.text
    files = response.json()["files"]
    assert [f["status"] for f in files] == ["stored"] * 5 + ["duplicate"]
    assert syncs and all(named == 0 for _, named in syncs)
    assert set().union(*(keys for keys, _ in syncs)) == {f["sha256"] for f in files}


def test_a_disk_error_fails_the_request_but_keeps_the_files_before_it(
    api: Api, monkeypatch: pytest.MonkeyPatch
) -> None:
    ann = api.user("ann@example.org")
    pid = api.project(ann)["id"]
    photos = [jpeg_bytes(64, 48, (i * 50, 90, 90)) for i in range(4)]
    storage = api.app.state.storage
    real = storage.put_checked

    def failing_on_the_last(pieces: Any, check: Any, **kwargs: Any) -> Any:
        if b"".join(bytes(piece) for piece in pieces) == photos[3]:
            raise OSError(28, "No space left on device")
        return real(pieces, check, **kwargs)

    monkeypatch.setattr(storage, "put_checked", failing_on_the_last)
    body = multipart([("files", f"d{i}.jpg", data) for i, data in enumerate(photos)])
    failed = TestClient(api.app, raise_server_exceptions=False).post(
        f"/api/v1/projects/{pid}/images", content=body, headers=multipart_headers(ann)
    )
    assert_problem(failed, 500)
    listed = api.client.get(f"/api/v1/projects/{pid}/images", headers=ann).json()["items"]
    assert sorted(i["original_filename"] for i in listed) == ["d0.jpg", "d1.jpg", "d2.jpg"]
    assert _storage_bytes(api) == sum(map(len, photos[:3]))


def test_a_file_another_request_stored_first_becomes_a_duplicate(
    api: Api, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Two requests carry the same new photo: the other one commits between this
    one's duplicate lookup and its commit. The batch is redone file by file, the
    photo answers 'duplicate' of the other request's image, the rest are stored."""
    ann = api.user("ann@example.org")
    pid = api.project(ann)["id"]
    shared, own = jpeg_bytes(64, 48, (10, 200, 10)), jpeg_bytes(64, 48, (200, 10, 200))
    real = upload.UploadProcessor._existing_many
    raced: list[int] = []

    def lookup_then_lose_the_race(self: Any, keys: set[str]) -> dict[str, tuple[int, str]]:
        found = real(self, keys)
        if not raced:  # the first (batch) lookup: the other request commits right after
            raced.append(0)  # before posting: the other request looks up too
            other = api.client.post(
                f"/api/v1/projects/{pid}/images",
                files=[("files", ("other.jpg", shared, "image/jpeg"))],
                headers=ann,
            )
            raced[0] = other.json()["files"][0]["image_id"]
        return found

    monkeypatch.setattr(upload.UploadProcessor, "_existing_many", lookup_then_lose_the_race)
    body = multipart([("files", "mine.jpg", own), ("files", "shared.jpg", shared)])
    response = api.client.post(
        f"/api/v1/projects/{pid}/images", content=body, headers=multipart_headers(ann)
    )
    assert response.status_code == 200, response.text
    files = {f["filename"]: f for f in response.json()["files"]}
    assert files["mine.jpg"]["status"] == "stored"
    assert files["shared.jpg"]["status"] == "duplicate"
    assert files["shared.jpg"]["image_id"] == raced[0]
    listed = api.client.get(f"/api/v1/projects/{pid}/images", headers=ann).json()["items"]
    assert sorted(i["original_filename"] for i in listed) == ["mine.jpg", "other.jpg"]


def test_a_png_declaring_many_pixels_over_a_few_bytes_is_refused_at_upload(
    settings: Settings,
) -> None:
    # 12247 x 12247 is under the default 150 Mpx limit; its 100 bytes of image data
    # used to pass, and its thumbnail then failed with the stored file's path.
    app = create_app(settings.model_copy(update={"max_image_pixels": 150_000_000}))
    with TestClient(app) as client:
        api = Api(app=app, client=client)
        ann = api.user("ann@example.org")
        pid = api.project(ann)["id"]
        claim = png_header_claiming(12247, 12247)
        response = client.post(
            f"/api/v1/projects/{pid}/images",
            content=multipart([("files", "claims.png", claim)]),
            headers=multipart_headers(ann),
        )
        assert response.status_code == 200, response.text
        (outcome,) = response.json()["files"]
        assert outcome["status"] == "rejected"
        assert "truncated: its image data holds" in outcome["reason"]
        assert str(settings.storage_dir) not in response.text
        with app.state.sessionmaker() as session:
            assert session.scalar(select(func.count()).select_from(Image)) == 0
    app.state.engine.dispose()
