"""Photos no model can map: too small for the grid at upload (1x1, 1x10000), the
reason on the upload outcome and on the image, no predict job for them, grid changes
that re-judge them, and the cover exports that name them. Both databases."""

from __future__ import annotations

import csv
import io
from pathlib import Path

from sqlalchemy import select

from app.images.models import Image
from app.jobs.models import Job
from tests.app.conftest import Api, JobsEnv, assert_problem
from tests.app.helpers import jpeg_bytes, multipart, multipart_headers, png_bytes
from tests.support.factories import add_model_version


def _upload(api: Api, headers: dict[str, str], pid: int, files: list[tuple[str, bytes]]) -> dict:
    body = multipart([("files", name, data) for name, data in files])
    response = api.client.post(
        f"/api/v1/projects/{pid}/images", content=body, headers=multipart_headers(headers)
    )
    assert response.status_code == 200, response.text
    return {f["filename"]: f for f in response.json()["files"]}


def test_photos_smaller_than_the_grid_are_stored_with_the_reason(
    api: Api, sample_photo: Path
) -> None:
    ann = api.user("ann@example.org")
    pid = api.project(ann, grid_rows=5, grid_cols=8)["id"]
    photo = sample_photo.read_bytes()
    out = _upload(
        api,
        ann,
        pid,
        [
            ("speck.png", png_bytes(1, 1)),
            ("sliver.png", png_bytes(1, 10000)),
            ("just-fits.png", png_bytes(8, 5)),
            ("reef.jpg", photo),
            ("truncated.jpg", photo[: len(photo) // 3]),
        ],
    )
    speck, sliver = out["speck.png"], out["sliver.png"]
    assert speck["status"] == "stored" and sliver["status"] == "stored"
    assert speck["unmappable_reason"] == (
        "Too small to map: 1x1 px, but the grid of 5 rows x 8 columns needs at least "
        "8x5 px (a pixel per cell). Upload the full-size photo."
    )
    assert sliver["unmappable_reason"].startswith("Too small to map: 1x10000 px")
    # One pixel per cell is enough for the grid; a full photo is never marked.
    assert out["just-fits.png"]["unmappable_reason"] is None
    assert out["reef.jpg"]["status"] == "stored" and out["reef.jpg"]["unmappable_reason"] is None
    # A truncated file never reaches the store: refused, not stored as unmappable.
    assert out["truncated.jpg"]["status"] == "rejected"
    assert out["truncated.jpg"]["unmappable_reason"] is None

    image = api.client.get(f"/api/v1/images/{speck['image_id']}", headers=ann).json()
    assert image["unmappable"] == "too_small"
    assert image["unmappable_reason"] == speck["unmappable_reason"]
    listed = api.client.get(f"/api/v1/projects/{pid}/images", headers=ann).json()["items"]
    marks = {i["original_filename"]: i["unmappable"] for i in listed}
    assert marks == {
        "speck.png": "too_small",
        "sliver.png": "too_small",
        "just-fits.png": None,
        "reef.jpg": None,
    }
    # Sending the same tiny photo again: a duplicate of the stored one.
    again = _upload(api, ann, pid, [("speck-again.png", png_bytes(1, 1))])
    assert again["speck-again.png"]["status"] == "duplicate"
    assert again["speck-again.png"]["image_id"] == speck["image_id"]


def test_a_grid_change_judges_the_photos_again(api: Api) -> None:
    ann = api.user("ann@example.org")
    pid = api.project(ann, grid_rows=2, grid_cols=3)["id"]
    out = _upload(api, ann, pid, [("small.png", png_bytes(6, 4)), ("big.jpg", jpeg_bytes(64, 48))])
    small, big = out["small.png"]["image_id"], out["big.jpg"]["image_id"]
    assert out["small.png"]["unmappable_reason"] is None

    def kinds() -> dict[int, str | None]:
        with api.app.state.sessionmaker() as session:
            return dict(session.execute(select(Image.id, Image.unmappable)).all())

    finer = api.client.patch(
        f"/api/v1/projects/{pid}", json={"grid_rows": 5, "grid_cols": 8}, headers=ann
    )
    assert finer.status_code == 200, finer.text
    assert kinds() == {small: "too_small", big: None}
    reason = api.client.get(f"/api/v1/images/{small}", headers=ann).json()["unmappable_reason"]
    assert reason.startswith("Too small to map: 6x4 px, but the grid of 5 rows x 8 columns")

    coarser = api.client.patch(f"/api/v1/projects/{pid}", json={"grid_rows": 4}, headers=ann)
    assert coarser.status_code == 200 and kinds() == {small: "too_small", big: None}
    back = api.client.patch(
        f"/api/v1/projects/{pid}", json={"grid_rows": 2, "grid_cols": 3}, headers=ann
    )
    assert back.status_code == 200 and kinds() == {small: None, big: None}
    # Hostile grid edits are refused before anything is judged again.
    for body in ({"grid_cols": 0}, {"grid_rows": "five"}, {"grid_cols": 10_000}):
        assert_problem(api.client.patch(f"/api/v1/projects/{pid}", json=body, headers=ann), 422)
    assert kinds() == {small: None, big: None}


def test_uploading_only_unmappable_photos_queues_no_predict_job(
    jobs_env: JobsEnv, tmp_path: Path
) -> None:
    api, owner, pid = jobs_env.api, jobs_env.owner, jobs_env.survey.project_id
    with api.app.state.sessionmaker() as session:
        add_model_version(session, api.app.state.storage, tmp_path, pid, status="active")

    def predict_jobs() -> list[Job]:
        with api.app.state.sessionmaker() as session:
            return list(session.scalars(select(Job).where(Job.kind == "predict")))

    _upload(api, owner, pid, [("speck.png", png_bytes(1, 1)), ("sliver.png", png_bytes(2, 9))])
    assert predict_jobs() == []
    out = _upload(api, owner, pid, [("speck2.png", png_bytes(1, 2)), ("ok.jpg", jpeg_bytes())])
    jobs = predict_jobs()
    assert len(jobs) == 1 and jobs[0].inputs["image_ids"] == [out["ok.jpg"]["image_id"]]


def _csv(api: Api, headers: dict[str, str], pid: int, kind: str) -> list[dict[str, str]]:
    response = api.client.get(
        f"/api/v1/projects/{pid}/exports/{kind}", headers={**headers, "Accept": "text/csv"}
    )
    assert response.status_code == 200, response.text
    return list(csv.DictReader(io.StringIO(response.text)))


def test_cover_exports_name_the_photos_that_cannot_be_mapped(api: Api) -> None:
    ann = api.user("ann@example.org")
    pid = api.project(ann, grid_rows=2, grid_cols=3)["id"]
    out = _upload(api, ann, pid, [("speck.png", png_bytes(1, 1)), ("ok.jpg", jpeg_bytes())])
    rows = {r["image"]: r for r in _csv(api, ann, pid, "cover-images")}
    assert rows["speck.png"]["cannot_map"] == out["speck.png"]["unmappable_reason"]
    assert rows["speck.png"]["cells_total"] == "0"
    assert rows["ok.jpg"]["cannot_map"] == "" and rows["ok.jpg"]["cells_total"] == "6"
    (site,) = _csv(api, ann, pid, "cover-sites")
    assert (site["images"], site["images_labelled"], site["images_unmappable"]) == ("2", "0", "1")
