"""Region crops of the original photo: the pixels match the original, the scale is the
one asked for, and bad or foreign requests get clear errors. The photo is the shared
underwater frame enlarged to a 4624x2600 camera's size (the frame itself is 904x470)."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from app.images.region import MAX_REGION_SIDE
from tests.app.conftest import Api, assert_problem

BIG = (4624, 2600)


@pytest.fixture(scope="module")
def big_photo(sample_photo: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("photo") / "luderick-4624x2600.jpg"
    with Image.open(sample_photo) as frame:
        frame.convert("RGB").resize(BIG, Image.Resampling.LANCZOS).save(path, quality=80)
    return path


def _upload_photo(api: Api, headers: dict[str, str], pid: int, photo: Path) -> int:
    files = [("files", ("luderick.jpg", photo.read_bytes(), "image/jpeg"))]
    out = api.client.post(f"/api/v1/projects/{pid}/images", files=files, headers=headers)
    assert out.status_code == 200, out.text
    image_id: int = out.json()["files"][0]["image_id"]
    return image_id


def test_native_and_scaled_crops_match_the_original(api: Api, big_photo: Path) -> None:
    ann = api.user("ann@example.org")
    pid = api.project(ann)["id"]
    image_id = _upload_photo(api, ann, pid, big_photo)
    original = np.asarray(Image.open(big_photo).convert("RGB"), dtype=np.float32)
    assert original.shape[:2] == (2600, 4624)

    native = api.client.get(
        f"/api/v1/images/{image_id}/region",
        params={"x": 2000, "y": 1000, "w": 300, "h": 200},
        headers=ann,
    )
    assert native.status_code == 200, native.text
    assert native.headers["content-type"] == "image/jpeg"
    assert float(native.headers["x-region-scale"]) == 1.0
    crop = np.asarray(Image.open(io.BytesIO(native.content)).convert("RGB"), dtype=np.float32)
    assert crop.shape[:2] == (200, 300)
    # The same pixels as the original (up to JPEG re-encoding), not a resized copy.
    assert np.abs(crop - original[1000:1200, 2000:2300]).mean() < 6

    scaled = api.client.get(
        f"/api/v1/images/{image_id}/region",
        params={"x": 0, "y": 0, "w": 4624, "h": 2600, "width": 578},
        headers=ann,
    )
    assert scaled.status_code == 200, scaled.text
    assert float(scaled.headers["x-region-scale"]) == pytest.approx(0.125)
    small = Image.open(io.BytesIO(scaled.content))
    assert small.size == (578, 325)
    expected = Image.open(big_photo).convert("RGB").resize((578, 325), Image.Resampling.BOX)
    diff = np.abs(np.asarray(small, np.float32) - np.asarray(expected, np.float32)).mean()
    assert diff < 8


@pytest.mark.parametrize(
    "params",
    [
        {"x": 4600, "y": 0, "w": 100, "h": 100},  # past the right edge
        {"x": 0, "y": 2550, "w": 100, "h": 100},  # past the bottom
        {"x": 0, "y": 0, "w": 100, "h": 100, "width": 200},  # enlarging
        {"x": 0, "y": 0, "w": 0, "h": 100},
        {"x": -1, "y": 0, "w": 10, "h": 10},
        {"x": "left", "y": 0, "w": 10, "h": 10},
        {"x": 0, "y": 0, "w": 10, "h": 10, "width": MAX_REGION_SIDE + 1},
        {"x": 0, "y": 0, "w": 10},  # h missing
    ],
)
def test_bad_regions_are_422(api: Api, big_photo: Path, params: dict[str, object]) -> None:
    ann = api.user("ann@example.org")
    pid = api.project(ann)["id"]
    image_id = _upload_photo(api, ann, pid, big_photo)
    out = api.client.get(f"/api/v1/images/{image_id}/region", params=params, headers=ann)
    assert_problem(out, 422)


def test_unknown_and_foreign_images_are_404(api: Api, big_photo: Path) -> None:
    ann = api.user("ann@example.org")
    bob = api.user("bob@example.org")
    pid = api.project(ann)["id"]
    image_id = _upload_photo(api, ann, pid, big_photo)
    params = {"x": 0, "y": 0, "w": 10, "h": 10}
    assert_problem(
        api.client.get(f"/api/v1/images/{image_id}/region", params=params, headers=bob), 404
    )
    assert_problem(api.client.get("/api/v1/images/999999/region", params=params, headers=ann), 404)
    assert api.client.get(f"/api/v1/images/{image_id}/region", params=params).status_code == 401


def test_region_decodes_through_the_image_memory_budget(api: Api, big_photo: Path) -> None:
    ann = api.user("ann@example.org")
    pid = api.project(ann)["id"]
    image_id = _upload_photo(api, ann, pid, big_photo)
    budget = api.app.state.image_budget
    budget.peak = 0
    out = api.client.get(
        f"/api/v1/images/{image_id}/region",
        params={"x": 0, "y": 0, "w": 64, "h": 64},
        headers=ann,
    )
    assert out.status_code == 200
    assert budget.peak >= 4624 * 2600 * 4
    assert budget.in_use == 0
    # A budget with no room and no waiting allowed answers 503 with Retry-After.
    held = budget.acquire(budget.limit)
    saved = budget.max_waiting
    budget.max_waiting = 0
    try:
        busy = api.client.get(
            f"/api/v1/images/{image_id}/region",
            params={"x": 0, "y": 0, "w": 64, "h": 64},
            headers=ann,
        )
    finally:
        budget.max_waiting = saved
        budget.release(held)
    assert_problem(busy, 503)
    assert busy.headers["retry-after"]
