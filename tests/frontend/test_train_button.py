"""Press Train once, in a real browser against a real service and worker, from an empty
project with a tagged folder imported: without CLIP weights SeaCLIP is skipped (said
before and after, never a failure) and every image gets a prediction; with the tiny CLIP
the SeaFeats + SeaCLIP ensemble is what the gallery, review, cover report and
``/predict`` show, and a newly uploaded photo carries both models' grids in the review
queue."""

from __future__ import annotations

import io
import time
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.frontend.conftest import running_service, sign_in
from tests.frontend.server import Service
from tests.frontend.test_survey_loop import api, shot

pytestmark = [pytest.mark.browser, pytest.mark.timeout(600)]

ROWS, COLS = 2, 3
# The trainings Train runs take the retraining policy's settings: tiny here.
TINY = {"epochs": 1, "patch_size": 32, "batch_size": 8}


@pytest.fixture(scope="module", params=["no-clip", "tiny-clip"])
def service(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[Service]:
    root = tmp_path_factory.mktemp(f"train-{request.param}")
    with running_service(root, tiny_clip=request.param == "tiny-clip") as svc:
        yield svc


def tagged_folder_zip(
    root: Path, images: int, *, rows: int = ROWS, cols: int = COLS, seed: int = 5
) -> bytes:
    """A DeepSeagrass-style tree (one folder per class) of synthetic survey photos."""
    from ml.synthetic import make_survey

    survey = make_survey(root, images=images, seed=seed, rows=rows, cols=cols, cell_size=(32, 32))
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as archive:
        for path in sorted(survey.root.rglob("*.png")):
            archive.write(path, str(path.relative_to(survey.root)))
    return buffer.getvalue()


def import_survey(page: Any, service: Service, pid: int, archive: bytes, images: int) -> None:
    """Import a tagged-folder zip into the project; every image arrives tagged."""
    imported = api(
        page,
        service,
        "POST",
        f"/projects/{pid}/imports",
        multipart={
            "file": {"name": "survey.zip", "mimeType": "application/zip", "buffer": archive}
        },
    )
    assert imported["labelled"] == images, imported


def tiny_project(page: Any, service: Service, name: str) -> int:
    """A new ROWS x COLS project whose trainings run one tiny epoch."""
    body = {"name": name, "grid_rows": ROWS, "grid_cols": COLS}
    pid = int(api(page, service, "POST", "/projects", data=body)["id"])
    policy = {"train_params": {"seafeats": TINY, "seaclip": TINY}}
    api(page, service, "PUT", f"/projects/{pid}/retraining-policy", data=policy)
    return pid


def wait_chain(page: Any, service: Service, pid: int, timeout_s: float = 400) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        job = api(page, service, "GET", f"/projects/{pid}/train")["job"]
        if job and job["state"] in ("succeeded", "failed", "cancelled"):
            return dict(job)
        page.wait_for_timeout(500)
    raise AssertionError(f"Train did not finish in {timeout_s} s")


def test_press_train_once(
    page: Any, service: Service, shots: Path, tmp_path: Path, request: pytest.FixtureRequest
) -> None:
    with_clip = "tiny-clip" in request.node.callspec.id
    tag = "clip" if with_clip else "no-clip"
    sign_in(page, service)
    pid = tiny_project(page, service, f"Train {tag}")
    import_survey(page, service, pid, tagged_folder_zip(tmp_path, 6), 6)

    # Before pressing: the plan, and why SeaCLIP will be skipped.
    page.goto(f"{service.url}/#/p/{pid}/models")
    plan = page.locator("#train-plan")
    plan.wait_for()
    if with_clip:
        assert "SeaCLIP" in plan.inner_text() and "skipped" not in plan.inner_text()
    else:
        assert "SeaCLIP will be skipped" in plan.inner_text()
        # Who can add the weights is said once; how, folded, for that person.
        notice = page.locator("#plan-notice")
        assert "The person who runs the server can add" in notice.inner_text()
        notice.locator("summary").click()
        assert "weights import" in page.inner_text("#plan-notice-how")
        assert page.locator("button[data-action=train_seaclip]").is_disabled()
    shot(page, shots, f"20-train-plan-{tag}")
    page.click("#train")
    dialog = page.locator("dialog[open]")
    dialog.wait_for()
    # SeaCLIP's step is skipped exactly when there are no CLIP weights (SimCLR's is
    # skipped either way: both trainings start from ImageNet weights).
    seaclip_step = dialog.locator("li[data-step='seaclip']")
    assert ("step-skipped" in (seaclip_step.get_attribute("class") or "")) is not with_clip
    assert "step-skipped" in (dialog.locator("li[data-step='simclr']").get_attribute("class") or "")
    shot(page, shots, f"21-train-dialog-{tag}")
    dialog.get_by_role("button", name="Start Train").click()
    page.wait_for_url("**/jobs")
    chain = wait_chain(page, service, pid)
    assert chain["state"] == "succeeded", chain
    card = page.locator(f"article.job[data-job-id='{chain['id']}']")
    card.locator(".badge:has-text('succeeded')").wait_for(timeout=30_000)
    steps = card.locator(".train-steps").inner_text()
    if not with_clip:
        assert "skipped: this server has no CLIP weights" in steps  # and after
    shot(page, shots, f"22-train-done-{tag}", full=True)

    # Every image has a prediction of what serves, and no job failed.
    serving = api(page, service, "GET", f"/projects/{pid}")["serving"]
    jobs = api(page, service, "GET", f"/projects/{pid}/jobs", params={"limit": 100})["items"]
    assert [j for j in jobs if j["state"] != "succeeded"] == []
    preds = api(page, service, "GET", f"/projects/{pid}/predictions", params={"limit": 1000})
    images = api(page, service, "GET", f"/projects/{pid}/images", params={"limit": 100})["items"]
    for version_id in [serving["version_id"], *serving["member_ids"]]:
        have = {p["image_id"] for p in preds if p["model_version_id"] == version_id}
        assert have == {i["id"] for i in images}, (version_id, serving)
    if not with_clip:
        assert serving["kinds"] == ["seafeats"]
        return

    # With CLIP: the ensemble of the two serves, and every screen names it.
    assert serving["kind"] == "ensemble" and serving["kinds"] == ["seafeats", "seaclip"]
    label = serving["label"]
    page.goto(f"{service.url}/#/p/{pid}/gallery")
    page.wait_for_selector(f"#gallery-serving:has-text('{label}')")
    shot(page, shots, "23-gallery-ensemble")
    page.goto(f"{service.url}/#/p/{pid}/review/{images[0]['id']}")
    page.wait_for_selector(f"#review-serving:has-text('{label}')")
    shot(page, shots, "24-review-ensemble")
    page.goto(f"{service.url}/#/p/{pid}/cover")
    page.wait_for_selector(f"#cover-serving:has-text('{label}')")
    shot(page, shots, "25-cover-ensemble")
    photo = (Path(__file__).parent / "fixtures" / "thumb.jpg").read_bytes()
    answer = api(
        page,
        service,
        "POST",
        f"/predict?project_id={pid}",
        multipart={"file": {"name": "photo.jpg", "mimeType": "image/jpeg", "buffer": photo}},
    )
    assert [m["id"] for m in answer["model_versions"]] == serving["member_ids"]

    # A new photo is predicted by the ensemble and each member: the review queue sees
    # both models on it.
    uploaded = api(
        page,
        service,
        "POST",
        f"/projects/{pid}/images",
        multipart={"files": {"name": "new.jpg", "mimeType": "image/jpeg", "buffer": photo}},
    )
    (new_id,) = [f["image_id"] for f in uploaded["files"] if f["status"] == "stored"]
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        mine = api(page, service, "GET", f"/projects/{pid}/images/{new_id}/predictions")
        if {p["model_version_id"] for p in mine} >= {serving["version_id"], *serving["member_ids"]}:
            break
        page.wait_for_timeout(500)
    queue = api(page, service, "GET", f"/projects/{pid}/review-queue", params={"cells": 6})
    item = next(i for i in queue["items"] if i["image_id"] == new_id)
    assert all(set(c["labels_by_kind"]) == {"seafeats", "seaclip"} for c in item["cells"])
