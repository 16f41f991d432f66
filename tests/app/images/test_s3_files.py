"""The image endpoints on an S3 store (a real S3 server on loopback): uploads land in
the bucket, files stream back whole or by byte range, derivatives are cached in the
bucket, and deleting removes the object."""

from __future__ import annotations

import hashlib
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from app.config import Settings
from app.main import create_app
from app.storage import S3Storage
from app.storage.derivatives import derivative_key
from tests.app.conftest import Api, assert_problem
from tests.support.s3server import S3Server


@pytest.fixture
def s3_api(settings: Settings, s3_server: S3Server, tmp_path: Path) -> Iterator[Api]:
    bucket = s3_server.make_bucket(f"api-{uuid.uuid4().hex[:12]}")
    env = s3_server.env(bucket)
    remote = settings.model_copy(
        update={
            "storage_url": env["SEAGRASS_STORAGE_URL"],
            "s3_endpoint_url": env["SEAGRASS_S3_ENDPOINT_URL"],
            "s3_region": env["SEAGRASS_S3_REGION"],
            "s3_access_key_id": env["SEAGRASS_S3_ACCESS_KEY_ID"],
            "s3_secret_access_key": env["SEAGRASS_S3_SECRET_ACCESS_KEY"],
            "scratch_dir": tmp_path / "scratch",
        }
    )
    app = create_app(remote)
    with TestClient(app) as client:
        yield Api(app=app, client=client)
    app.state.engine.dispose()


def test_upload_serve_ranges_derivatives_and_delete(s3_api: Api, sample_photo: Path) -> None:
    api = s3_api
    store = api.app.state.storage
    assert isinstance(store, S3Storage)
    ann = api.user("ann@example.org")
    pid = api.project(ann)["id"]
    data = sample_photo.read_bytes()
    out = api.client.post(
        f"/api/v1/projects/{pid}/images",
        files=[("files", ("luderick.jpg", data, "image/jpeg"))],
        headers=ann,
    )
    assert out.status_code == 200, out.text
    (stored,) = out.json()["files"]
    assert stored["status"] == "stored", stored
    image_id, sha = stored["image_id"], hashlib.sha256(data).hexdigest()
    assert store.read_bytes(sha) == data
    assert not (api.app.state.settings.storage_dir / sha[:2]).exists(), "nothing kept locally"

    whole = api.client.get(f"/api/v1/images/{image_id}/file", headers=ann)
    assert whole.status_code == 200 and whole.content == data
    assert whole.headers["accept-ranges"] == "bytes"
    assert int(whole.headers["content-length"]) == len(data)
    part = api.client.get(
        f"/api/v1/images/{image_id}/file", headers={**ann, "Range": "bytes=100-1099"}
    )
    assert part.status_code == 206 and part.content == data[100:1100]
    assert part.headers["content-range"] == f"bytes 100-1099/{len(data)}"
    tail = api.client.get(f"/api/v1/images/{image_id}/file", headers={**ann, "Range": "bytes=-10"})
    assert tail.status_code == 206 and tail.content == data[-10:]
    outside = api.client.get(
        f"/api/v1/images/{image_id}/file", headers={**ann, "Range": f"bytes={len(data)}-"}
    )
    assert outside.status_code == 416
    assert outside.headers["content-range"] == f"bytes */{len(data)}"
    for hostile in ("bytes=5-2", f"bytes={10**30}-", "bytes=-0"):
        refused = api.client.get(
            f"/api/v1/images/{image_id}/file", headers={**ann, "Range": hostile}
        )
        assert refused.status_code == 416, hostile
    for ignored in ("bytes=abc", "items=0-5", "bytes=-", "bytes=0-1,5-9", "x" * 5000):
        whole_again = api.client.get(
            f"/api/v1/images/{image_id}/file", headers={**ann, "Range": ignored}
        )
        assert whole_again.status_code == 200 and whole_again.content == data, ignored
    odd = api.client.get(
        f"/api/v1/images/{image_id}/file", headers={**ann, "Range": "bytes=0-1,5-9"}
    )
    assert odd.status_code == 200 and odd.content == data  # several ranges: the whole file

    thumb = api.client.get(f"/api/v1/images/{image_id}/thumbnail", headers=ann)
    assert thumb.status_code == 200 and thumb.content[:3] == b"\xff\xd8\xff"
    assert store.read_bytes(derivative_key(sha, "thumb")) == thumb.content
    display = api.client.get(f"/api/v1/images/{image_id}/display", headers=ann)
    assert display.status_code == 200 and store.exists(derivative_key(sha, "display"))

    store.delete(derivative_key(sha, "display"))
    store.delete(sha)  # the object vanished from the bucket behind the API's back
    assert_problem(api.client.get(f"/api/v1/images/{image_id}/file", headers=ann), 404)
    assert api.client.delete(f"/api/v1/images/{image_id}", headers=ann).status_code == 204
    assert store.temp_objects() == []
