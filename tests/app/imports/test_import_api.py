"""Import through the API (zip) and the CLI (folder), on SQLite and PostgreSQL."""

from __future__ import annotations

import io
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image as PILImage

from app import cli
from app.config import Settings, get_settings
from app.imagebudget import ImageMemoryBudget
from app.labels.models import LabelEvent
from app.main import create_app
from tests.app.conftest import Api, assert_problem
from tests.app.helpers import png_header_claiming
from tests.app.test_imagebudget import bomb_png


def _jpeg(seed: int) -> bytes:
    out = io.BytesIO()
    PILImage.new("RGB", (64, 40), (seed * 37 % 256, seed * 91 % 256, 90)).save(out, "JPEG")
    return out.getvalue()


def _png(seed: int) -> bytes:
    out = io.BytesIO()
    PILImage.new("RGB", (40, 40), (20, seed * 53 % 256, 200)).save(out, "PNG")
    return out.getvalue()


def _zip(entries: dict[str, bytes], compression: int = zipfile.ZIP_DEFLATED) -> bytes:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=compression) as archive:
        for name, data in entries.items():
            archive.writestr(zipfile.ZipInfo(name), data, compress_type=compression)
    return buffer.getvalue()


def _post(api: Api, pid: int, headers: dict[str, str], data: bytes, **params: Any) -> Any:
    return api.client.post(
        f"/api/v1/projects/{pid}/imports",
        files={"file": ("survey.zip", data, "application/zip")},
        headers=headers,
        params=params,
    )


def _labels(api: Api, pid: int, headers: dict[str, str]) -> dict[str, str | None]:
    page = api.client.get(f"/api/v1/projects/{pid}/images", headers=headers).json()
    return {item["original_filename"]: item["label_name"] for item in page["items"]}


def test_zip_import_labels_from_folders_and_applies_metadata(api: Api) -> None:
    owner = api.user("owner@example.org")
    pid = api.project(owner)["id"]
    archive = _zip(
        {
            "metadata.csv": b"filename,site,latitude,longitude\ns1.jpg,Bay,-27.5,153.2\n",
            "Train/Strappy/s1.jpg": _jpeg(1),
            "Train/Strappy/s2.jpg": _jpeg(2),
            "Train/ferny/f1.png": _png(3),
            "loose.jpg": _jpeg(4),
            "Unknown/u1.jpg": _jpeg(5),
            "__MACOSX/Train/Strappy/._s1.jpg": b"junk",
            "Train/Strappy/broken.jpg": b"\xff\xd8\xff\xe0 truncated",
            "../../escape.jpg": _jpeg(6),
            "notes.txt": b"hello",
        }
    )
    response = _post(api, pid, owner, archive)
    assert response.status_code == 200, response.text
    body = response.json()
    assert (body["stored"], body["duplicate"], body["labelled"]) == (5, 0, 3)
    files = {f["path"]: f for f in body["files"]}
    assert files["Train/Strappy/s1.jpg"]["label"] == "Strappy"
    assert files["Train/ferny/f1.png"]["label"] == "Ferny"
    assert files["loose.jpg"]["label"] is None and files["loose.jpg"]["status"] == "stored"
    assert files["Train/Strappy/broken.jpg"]["status"] == "rejected"
    assert "escapes" in files["../../escape.jpg"]["reason"]
    assert files["notes.txt"]["status"] == "rejected"
    assert "metadata.csv" not in files and not any("MACOSX" in p for p in files)
    assert body["metadata"]["matched"] == 1
    labels = _labels(api, pid, owner)
    assert labels == {"s1.jpg": "Strappy", "s2.jpg": "Strappy", "f1.png": "Ferny",
                      "loose.jpg": None, "u1.jpg": None}  # fmt: skip
    page = api.client.get(f"/api/v1/projects/{pid}/images", params={"site": "Bay"},
                          headers=owner).json()  # fmt: skip
    assert [i["original_filename"] for i in page["items"]] == ["s1.jpg"]
    # Labels set by an import are in the audit trail like any other.
    with api.app.state.sessionmaker() as session:
        assert session.query(LabelEvent).filter(LabelEvent.project_id == pid).count() == 3

    # Importing again: all duplicates; a re-sorted file keeps its label unless asked.
    again = _zip({"Ferny/s1.jpg": _jpeg(1), "Strappy/s2.jpg": _jpeg(2)})
    body = _post(api, pid, owner, again).json()
    assert (body["stored"], body["duplicate"]) == (0, 2)
    assert "kept its label Strappy" in body["files"][0]["reason"]
    assert _labels(api, pid, owner)["s1.jpg"] == "Strappy"
    body = _post(api, pid, owner, again, overwrite_labels="true").json()
    assert _labels(api, pid, owner)["s1.jpg"] == "Ferny"


def test_raw_application_zip_body(api: Api) -> None:
    owner = api.user("raw@example.org")
    pid = api.project(owner)["id"]
    response = api.client.post(
        f"/api/v1/projects/{pid}/imports",
        content=_zip({"Rounded/r.jpg": _jpeg(7)}),
        headers={**owner, "Content-Type": "application/zip"},
    )
    assert response.status_code == 200, response.text
    assert response.json()["files"][0]["label"] == "Rounded"


def test_hostile_imports(api: Api, settings: Settings) -> None:
    owner = api.user("owner3@example.org")
    viewer = api.user("viewer@example.org")
    stranger = api.user("stranger@example.org")
    pid = api.project(owner)["id"]
    api.add_member(owner, pid, "viewer@example.org", "viewer")
    good = _zip({"Strappy/a.jpg": _jpeg(1)})

    body = assert_problem(_post(api, pid, owner, b"this is not a zip file"), 415)
    assert "not a readable zip" in body["detail"]
    assert_problem(_post(api, pid, owner, good[: len(good) // 2]), 415)  # truncated
    response = api.client.post(f"/api/v1/projects/{pid}/imports", content=good,
                               headers={**owner, "Content-Type": "text/plain"})  # fmt: skip
    assert_problem(response, 415)
    response = api.client.post(f"/api/v1/projects/{pid}/imports",
                               files={"other": ("x.zip", good)}, headers=owner)  # fmt: skip
    assert "no 'file' part" in assert_problem(response, 422)["detail"]
    assert_problem(_post(api, pid, owner, _zip({"notes.txt": b"x"})), 422)

    # Zip bomb: 40 MiB of zeros declared, in a ~40 KiB archive; limit is 16 MiB total.
    bomb = _zip({f"Strappy/{i}.jpg": b"\0" * (1024 * 1024) for i in range(40)})
    assert len(bomb) < 200_000
    mib = 1024 * 1024
    assert settings.max_request_bytes == 16 * mib and settings.max_upload_bytes == 2 * mib
    body = assert_problem(_post(api, pid, owner, bomb), 413)
    assert "unpacks to more than" in body["detail"]
    # One member bigger than the per-file limit is refused on its own.
    body = _post(api, pid, owner, _zip({"Strappy/big.jpg": b"\0" * 3 * mib,
                                        "Strappy/ok.jpg": _jpeg(9)})).json()  # fmt: skip
    assert body["stored"] == 1 and body["rejected"] == 1
    # An archive larger than the request limit is cut off as it arrives.
    huge = b"PK" + b"\0" * (17 * mib)
    assert_problem(_post(api, pid, owner, huge), 413)

    # ... also when no Content-Length is declared (chunked): counted as bytes arrive.
    # (TestClient buffers the body client-side, so only the answer is checked here.)
    def endless() -> Any:
        for _ in range(40):
            yield b"\0" * mib

    response = api.client.post(f"/api/v1/projects/{pid}/imports", content=endless(),
                               headers={**owner, "Content-Type": "application/zip"})  # fmt: skip
    assert "exceeds the limit" in assert_problem(response, 413)["detail"]

    assert_problem(_post(api, pid, viewer, good), 403)
    assert_problem(_post(api, pid, stranger, good), 404)
    assert_problem(_post(api, 424242, owner, good), 404)
    assert_problem(api.client.post(f"/api/v1/projects/{pid}/imports", content=good), 401)
    assert not list((settings.storage_dir / ".tmp").iterdir())


@pytest.fixture
def cli_env(api: Api, settings: Settings, monkeypatch: pytest.MonkeyPatch) -> Api:
    monkeypatch.setenv("SEAGRASS_DATABASE_URL", settings.database_url)
    monkeypatch.setenv("SEAGRASS_STORAGE_DIR", str(settings.storage_dir))
    get_settings.cache_clear()
    yield api  # type: ignore[misc]
    get_settings.cache_clear()


def test_cli_import_folder(
    cli_env: Api, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    api = cli_env
    owner = api.user("admin@example.org", admin=True)
    pid = api.project(owner, name="Moreton Bay")["id"]
    root = tmp_path / "DeepSeagrass"
    for folder, index in (("Strappy", 1), ("Strappy", 2), ("Background", 3), ("Odd", 4)):
        (root / folder).mkdir(parents=True, exist_ok=True)
        (root / folder / f"img{index}.jpg").write_bytes(_jpeg(index))
    (root / "Strappy" / "readme.txt").write_text("not an image")
    (root / "metadata.csv").write_text("filename,site\nimg1.jpg,North\n")

    assert cli.main(["import", "--project", "moreton bay", str(root)]) == 0
    out = capsys.readouterr().out
    assert "4 stored, 0 duplicate, 1 rejected, 3 labelled" in out
    assert "metadata.csv: 1 of 1 rows matched" in out
    assert _labels(api, pid, owner) == {"img1.jpg": "Strappy", "img2.jpg": "Strappy",
                                        "img3.jpg": "Background", "img4.jpg": None}  # fmt: skip
    assert cli.main(["import", "--project", str(pid), str(root)]) == 0
    assert "0 stored, 4 duplicate" in capsys.readouterr().out

    assert cli.main(["import", "--project", "nope", str(root)]) == 1
    assert "no project with id or name 'nope'" in capsys.readouterr().err
    assert cli.main(["import", "--project", str(pid), str(tmp_path / "missing")]) == 1
    assert "not a folder" in capsys.readouterr().err
    assert cli.main(["import", "--project", str(pid), "--user", "x@y.z", str(root)]) == 1
    assert "no user with email" in capsys.readouterr().err


def test_archive_is_not_held_to_the_json_body_limit(settings: Settings) -> None:
    # A zip larger than the app-wide JSON body limit, well within the import limits.
    small_bodies = settings.model_copy(update={"max_body_bytes": 64 * 1024})
    app = create_app(small_bodies)
    with TestClient(app) as client:
        api = Api(app=app, client=client)
        owner = api.user("big@example.org")
        pid = api.project(owner)["id"]
        noise = np.random.default_rng(0).integers(0, 256, (300, 400, 3), dtype=np.uint8)
        out = io.BytesIO()
        PILImage.fromarray(noise).save(out, "JPEG", quality=95)
        archive = _zip({"Strappy/big.jpg": out.getvalue()}, zipfile.ZIP_STORED)
        assert len(archive) > 64 * 1024
        response = _post(api, pid, owner, archive)
        assert response.status_code == 200, response.text
        assert response.json()["stored"] == 1
    app.state.engine.dispose()


def test_zip_import_takes_image_memory_for_the_members_it_decodes(api: Api) -> None:
    """An archive's members go through the process's image memory budget as uploaded
    files do: a member that must be decoded waits for it (and is refused as busy when
    none frees up), one whose structure settles its check needs none."""
    owner = api.user("owner@example.org")
    pid = api.project(owner)["id"]
    budget: ImageMemoryBudget = api.app.state.image_budget
    archive = _zip({"Strappy/bomb.png": bomb_png(3000, 2000), "Ferny/plain.png": _png(1)})
    imported = _post(api, pid, owner, archive)
    assert imported.status_code == 200, imported.text
    assert imported.json()["stored"] == 2
    # The decode took its pixels' worth (4 bytes each) and gave it back.
    assert budget.peak >= 3000 * 2000 * 4 and budget.in_use == 0

    budget.wait_s, budget.max_waiting = 0.3, 0
    held = budget.acquire(budget.limit)
    try:
        busy = _post(
            api,
            pid,
            owner,
            _zip({"Strappy/late.png": bomb_png(3000, 1999), "Ferny/p.png": _png(2)}),
        )
    finally:
        budget.release(held)
    assert busy.status_code == 200, busy.text
    files = {f["path"]: f for f in busy.json()["files"]}
    assert files["Strappy/late.png"]["status"] == "rejected"
    assert "busy" in files["Strappy/late.png"]["reason"]
    assert files["Ferny/p.png"]["status"] == "stored"
    assert budget.in_use == 0


def _with_wrong_crc(archive: bytes, name: str) -> bytes:
    """The archive with ``name``'s CRC-32 in the central directory off by one: reading
    the member to its end fails, reading part of it does not."""
    data = bytearray(archive)
    entry = data.index(b"PK\x01\x02")  # the first central directory entry
    while data[entry + 46 : entry + 46 + len(name)] != name.encode():
        entry = data.index(b"PK\x01\x02", entry + 4)
    crc = int.from_bytes(data[entry + 16 : entry + 20], "little")
    data[entry + 16 : entry + 20] = ((crc + 1) % 2**32).to_bytes(4, "little")
    return bytes(data)


def test_a_member_refused_from_its_first_bytes_is_not_inflated_further(api: Api) -> None:
    # A PNG header over the pixel limit, then 1.5 MB of padding whose end does not
    # match its CRC: inflating it to the end would fail the whole archive.
    owner = api.user("owner@example.org")
    pid = api.project(owner)["id"]
    claim = png_header_claiming(20_000, 20_000) + bytes(1_500_000)
    archive = _with_wrong_crc(
        _zip({"Dense/claims.png": claim, "Dense/ok.jpg": _jpeg(1)}), "Dense/claims.png"
    )
    response = _post(api, pid, owner, archive)
    assert response.status_code == 200, response.text
    files = {f["path"]: f for f in response.json()["files"]}
    assert files["Dense/claims.png"]["status"] == "rejected"
    assert "too many pixels" in files["Dense/claims.png"]["reason"]
    assert files["Dense/ok.jpg"]["status"] == "stored"
