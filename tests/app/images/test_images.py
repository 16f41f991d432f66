"""Listing with filters and keyset pages, detail, edits, delete, and file downloads."""

from __future__ import annotations

from typing import Any

import pytest

from app.images.models import Image
from tests.app.conftest import Api, assert_problem
from tests.app.helpers import jpeg_bytes, png_header_claiming


def _upload(api: Api, headers: dict[str, str], pid: int, count: int) -> list[int]:
    files = [
        ("files", (f"img{i:03d}.jpg", jpeg_bytes(colour=(i, 255 - i, 7)), "image/jpeg"))
        for i in range(count)
    ]
    out = api.client.post(f"/api/v1/projects/{pid}/images", files=files, headers=headers)
    assert out.status_code == 200, out.text
    assert all(f["status"] == "stored" for f in out.json()["files"])
    return [f["image_id"] for f in out.json()["files"]]


def _ids(api: Api, headers: dict[str, str], pid: int, **params: Any) -> list[int]:
    out = api.client.get(f"/api/v1/projects/{pid}/images", params=params, headers=headers)
    assert out.status_code == 200, out.text
    return [i["id"] for i in out.json()["items"]]


def test_keyset_pagination_walks_every_image_once(api: Api) -> None:
    ann = api.user("ann@example.org")
    pid = api.project(ann)["id"]
    ids = _upload(api, ann, pid, 7)
    seen: list[int] = []
    cursor = None
    pages = 0
    while True:
        params: dict[str, Any] = {"limit": 3}
        if cursor:
            params["cursor"] = cursor
        page = api.client.get(f"/api/v1/projects/{pid}/images", params=params, headers=ann).json()
        seen += [i["id"] for i in page["items"]]
        pages += 1
        cursor = page["next_cursor"]
        if cursor is None:
            break
    assert seen == sorted(ids) and pages == 3
    for bad in ["abc", "-1", "1 OR 1=1", "9" * 40, "²", "١٢"]:
        out = api.client.get(f"/api/v1/projects/{pid}/images", params={"cursor": bad}, headers=ann)
        assert_problem(out, 422)
    for limit in [0, 501, -5]:
        out = api.client.get(f"/api/v1/projects/{pid}/images", params={"limit": limit}, headers=ann)
        assert_problem(out, 422)


def test_filters(api: Api) -> None:
    ann = api.user("ann@example.org")
    pid = api.project(ann, grid_rows=1, grid_cols=2)["id"]
    a, b, c, d = _upload(api, ann, pid, 4)
    api.client.post(
        f"/api/v1/projects/{pid}/image-labels",
        json={"items": [{"image_id": a, "label": "Ferny"}, {"image_id": b, "label": 3}]},
        headers=ann,
    )
    api.client.patch(f"/api/v1/images/{c}", json={"site": "North"}, headers=ann)
    cells = [{"row": 0, "col": 0, "label": 1}]
    api.client.put(
        f"/api/v1/images/{a}/cells", json={"base_version": 0, "cells": cells}, headers=ann
    )
    full = [*cells, {"row": 0, "col": 1, "label": 0}]
    api.client.put(
        f"/api/v1/images/{b}/cells", json={"base_version": 0, "cells": full}, headers=ann
    )

    assert _ids(api, ann, pid, label="Ferny") == [a]
    assert _ids(api, ann, pid, label="ferny") == [a]
    assert _ids(api, ann, pid, label="3") == [b]
    assert _ids(api, ann, pid, unlabelled="true") == [c, d]
    assert _ids(api, ann, pid, unlabelled="false") == [a, b]
    assert _ids(api, ann, pid, review="partly") == [a]
    assert _ids(api, ann, pid, review="reviewed") == [b]
    assert _ids(api, ann, pid, review="none") == [c, d]
    assert _ids(api, ann, pid, site="North") == [c]
    assert _ids(api, ann, pid, filename="img00") == [a, b, c, d]
    assert _ids(api, ann, pid, filename="003") == [d]
    assert _ids(api, ann, pid, has_prediction="false") == [a, b, c, d]
    assert _ids(api, ann, pid, has_prediction="true") == []
    assert _ids(api, ann, pid, uncertainty_min=0.2, uncertainty_max=0.9) == []
    listed = api.client.get(f"/api/v1/projects/{pid}/images", headers=ann).json()["items"]
    assert {i["id"]: i["review_state"] for i in listed} == {
        a: "partly",
        b: "reviewed",
        c: "none",
        d: "none",
    }
    assert listed[0]["label_name"] == "Ferny" and listed[0]["cells_reviewed"] == 1


@pytest.mark.parametrize(
    "params",
    [
        {"site": "x' OR '1'='1"},
        {"site": "'; DROP TABLE images; --"},
        {"filename": "%"},
        {"filename": "_"},
        {"filename": "\\"},
        {"filename": "' UNION SELECT password_hash FROM users --"},
    ],
)
def test_filter_values_that_look_like_sql_are_harmless(api: Api, params: dict[str, str]) -> None:
    ann = api.user("ann@example.org")
    pid = api.project(ann)["id"]
    _upload(api, ann, pid, 2)
    assert _ids(api, ann, pid, **params) == []
    assert len(_ids(api, ann, pid)) == 2  # the table is still there


@pytest.mark.parametrize(
    "params",
    [
        {"label": "1 OR 1=1"},
        {"label": "Ferny'; --"},
        {"label": "99"},
        {"label": "²"},
        {"review": "all' --"},
        {"uncertainty_min": "1; DROP TABLE images"},
        {"uncertainty_max": "2"},
        {"unlabelled": "maybe"},
    ],
)
def test_invalid_filter_values_are_422(api: Api, params: dict[str, str]) -> None:
    ann = api.user("ann@example.org")
    pid = api.project(ann)["id"]
    out = api.client.get(f"/api/v1/projects/{pid}/images", params=params, headers=ann)
    assert_problem(out, 422)


def test_get_edit_delete_and_file_endpoints(api: Api) -> None:
    ann = api.user("ann@example.org")
    pid = api.project(ann)["id"]
    data = jpeg_bytes(640, 480)
    (image_id,) = (
        api.client.post(
            f"/api/v1/projects/{pid}/images",
            files=[("files", ("reef.jpg", data, "image/jpeg"))],
            headers=ann,
        ).json()["files"][0]["image_id"],
    )
    detail = api.client.get(f"/api/v1/images/{image_id}", headers=ann).json()
    assert detail["grid_rows"] == 5 and detail["cells"] == [] and detail["labels_version"] == 0

    original = api.client.get(f"/api/v1/images/{image_id}/file", headers=ann)
    assert original.status_code == 200 and original.content == data
    assert original.headers["etag"] == f'"{detail["sha256"]}"'
    assert "immutable" in original.headers["cache-control"]
    cached = api.client.get(
        f"/api/v1/images/{image_id}/file",
        headers={**ann, "If-None-Match": original.headers["etag"]},
    )
    assert cached.status_code == 304 and cached.content == b""
    thumb = api.client.get(f"/api/v1/images/{image_id}/thumbnail", headers=ann)
    assert thumb.status_code == 200 and thumb.headers["content-type"] == "image/jpeg"
    assert thumb.content[:3] == b"\xff\xd8\xff" and len(thumb.content) < len(data)
    display = api.client.get(f"/api/v1/images/{image_id}/display", headers=ann)
    assert display.status_code == 200

    edited = api.client.patch(
        f"/api/v1/images/{image_id}",
        json={"site": "Reef", "latitude": -27.1, "depth": 3},
        headers=ann,
    )
    assert edited.status_code == 200 and edited.json()["site"] == "Reef"
    assert_problem(
        api.client.patch(f"/api/v1/images/{image_id}", json={"latitude": 91}, headers=ann), 422
    )

    assert api.client.delete(f"/api/v1/images/{image_id}", headers=ann).status_code == 204
    assert_problem(api.client.get(f"/api/v1/images/{image_id}", headers=ann), 404)
    assert_problem(api.client.get("/api/v1/images/0", headers=ann), 404)
    storage = api.app.state.storage
    assert not storage.exists(detail["sha256"])


def test_delete_keeps_a_file_another_image_still_uses(api: Api) -> None:
    ann = api.user("ann@example.org")
    data = jpeg_bytes()
    images = []
    for name in ["One", "Two"]:
        pid = api.project(ann, name=name)["id"]
        out = api.client.post(
            f"/api/v1/projects/{pid}/images",
            files=[("files", ("a.jpg", data, "image/jpeg"))],
            headers=ann,
        )
        images.append(out.json()["files"][0])
    assert (
        api.client.delete(f"/api/v1/images/{images[0]['image_id']}", headers=ann).status_code == 204
    )
    assert (
        api.client.get(f"/api/v1/images/{images[1]['image_id']}/file", headers=ann).content == data
    )
    second_project = api.client.get("/api/v1/projects", headers=ann).json()[-1]["id"]
    assert api.client.delete(f"/api/v1/projects/{second_project}", headers=ann).status_code == 204
    assert not api.app.state.storage.exists(images[1]["sha256"])


def test_prediction_and_uncertainty_filters(api: Api) -> None:
    from app.modelversions.models import ModelVersion
    from app.predictions.models import Prediction

    ann = api.user("ann@example.org")
    pid = api.project(ann, grid_rows=1, grid_cols=1)["id"]
    sure, unsure, none = _upload(api, ann, pid, 3)
    with api.app.state.sessionmaker() as session:
        version = ModelVersion(project_id=pid, kind="seafeats")
        session.add(version)
        session.flush()
        for image_id, uncertainty in [(sure, 0.05), (unsure, 0.8)]:
            session.add(
                Prediction(
                    image_id=image_id,
                    model_version_id=version.id,
                    rows=1,
                    cols=1,
                    probs=[[[0.5, 0.5, 0, 0]]],
                    labels=[[0]],
                    uncertainty=uncertainty,
                    margin=0.1,
                )
            )
        session.commit()
    assert _ids(api, ann, pid, has_prediction="true") == [sure, unsure]
    assert _ids(api, ann, pid, has_prediction="false") == [none]
    assert _ids(api, ann, pid, uncertainty_min=0.5) == [unsure]
    assert _ids(api, ann, pid, uncertainty_max=0.5) == [sure]
    assert _ids(api, ann, pid, uncertainty_min=0.9) == []


def test_a_stored_file_that_cannot_be_decoded_answers_without_a_server_path(api: Api) -> None:
    # A file stored before the upload check refused its kind (a PNG header claiming
    # many pixels over a few bytes): its derivatives fail, and say so in plain words.
    ann = api.user("ann@example.org")
    pid = api.project(ann)["id"]
    claim = png_header_claiming(4000, 3000)
    stored = api.app.state.storage.put_bytes(claim)
    with api.app.state.sessionmaker() as session:
        image = Image(
            project_id=pid,
            sha256=stored.key,
            original_filename="claims.png",
            width=4000,
            height=3000,
            size_bytes=stored.size,
            mime="image/png",
        )
        session.add(image)
        session.commit()
        image_id = image.id
    storage_dir = str(api.app.state.settings.storage_dir)
    for path in ("thumbnail", "display", "region?x=0&y=0&w=100&h=100"):
        response = api.client.get(f"/api/v1/images/{image_id}/{path}", headers=ann)
        body = assert_problem(response, 422)
        assert storage_dir not in response.text and stored.key not in response.text
        assert body["detail"] == (
            f"image {image_id}'s stored file cannot be decoded (corrupt, truncated or not "
            "an image); delete the image and upload the original again"
        )
