"""A reviewer's corrections pay back, in a real browser against a real service and
worker: after Train's first model, each save on the review screen says what it leads to
("1 more reviewed image starts a retraining", then the retraining that runs with its
corrections), the retraining runs by itself (a new project's default), and its outcome
shows on another screen until dismissed. Screenshots at desktop and phone width."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.frontend.conftest import running_service
from tests.frontend.server import Service
from tests.frontend.test_survey_loop import api, shot
from tests.frontend.test_train_button import (
    COLS,
    ROWS,
    TINY,
    import_survey,
    sign_in,
    tagged_folder_zip,
    wait_chain,
)

pytestmark = [pytest.mark.browser, pytest.mark.slow, pytest.mark.timeout(600)]


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Service]:
    # Without CLIP weights Train and retraining run SeaFeats alone: the shortest loop.
    with running_service(tmp_path_factory.mktemp("retrain-loop"), tiny_clip=False) as svc:
        yield svc


def review_and_save(page: Any, service: Service, pid: int, image_id: int) -> str:
    page.goto(f"{service.url}/#/p/{pid}/review/{image_id}")
    page.wait_for_selector(f"#grid-canvas[data-ready='1'][data-image='{image_id}']")
    page.keyboard.press("2")
    page.click("#fill-unreviewed")
    page.click("#save")
    page.wait_for_selector("#save-state:has-text('Saved')")
    line = page.locator("#retrain-next")
    line.wait_for(state="visible")
    return str(line.inner_text())


def wait_training(page: Any, service: Service, pid: int, timeout_s: float = 300) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        status = api(page, service, "GET", f"/projects/{pid}/retraining-status")
        if status["state"] != "running" and status["outcome"]:
            return dict(status)
        page.wait_for_timeout(500)
    raise AssertionError(f"the retraining did not finish in {timeout_s} s")


def test_review_save_retrain_outcome(
    page: Any, service: Service, shots: Path, tmp_path: Path
) -> None:
    page.set_viewport_size({"width": 1440, "height": 900})
    sign_in(page, service)
    pid = api(
        page,
        service,
        "POST",
        "/projects",
        data={"name": "Retrain loop", "grid_rows": ROWS, "grid_cols": COLS},
    )["id"]
    policy = api(
        page,
        service,
        "PUT",
        f"/projects/{pid}/retraining-policy",
        # Two reviewed images start a retraining here, to keep the test short.
        data={"train_params": {"seafeats": TINY}, "min_new_reviewed_images": 2},
    )
    assert policy["mode"] == "auto"  # a new project retrains by itself
    import_survey(page, service, pid, tagged_folder_zip(tmp_path, 6), 6)
    api(page, service, "POST", f"/projects/{pid}/train", data={})
    assert wait_chain(page, service, pid)["state"] == "succeeded"
    first = wait_training(page, service, pid)["outcome"]
    assert first["decision"] == "promoted" and "first SeaFeats model" in first["text"]

    # The first model's notice shows on every screen until dismissed.
    page.goto(f"{service.url}/#/p/{pid}/gallery")
    notice = page.locator(f"#retrain-notice[data-job='{first['job_id']}']")
    notice.wait_for(state="visible")
    page.click("#retrain-dismiss")
    assert page.locator("#retrain-notice").is_hidden()

    images = api(page, service, "GET", f"/projects/{pid}/images", params={"limit": 100})["items"]
    ids = sorted(i["id"] for i in images)
    said = review_and_save(page, service, pid, ids[0])
    assert said.startswith("1 more reviewed image starts a retraining"), said
    shot(page, shots, "retrain-01-review-next-1440")
    said = review_and_save(page, service, pid, ids[1])
    assert said.startswith(f"Retraining SeaFeats with your {2 * ROWS * COLS} corrections"), said
    assert page.locator(".toast.ok:has-text('A notice says what became of it')").count() == 1
    shot(page, shots, "retrain-02-review-running-1440")

    # The outcome, on another screen, in words.
    page.goto(f"{service.url}/#/p/{pid}/cover")
    done = wait_training(page, service, pid)["outcome"]
    assert done["job_id"] != first["job_id"]
    notice = page.locator(f"#retrain-notice[data-job='{done['job_id']}']")
    notice.wait_for(state="visible", timeout=30_000)
    text = notice.inner_text()
    assert f"your {2 * ROWS * COLS} corrections" in text.lower(), text
    assert done["decision"] in ("promoted", "kept"), done
    shot(page, shots, "retrain-03-outcome-cover-1440")
    page.set_viewport_size({"width": 390, "height": 844})
    page.wait_for_timeout(200)
    # At phone width the notice keeps to a few lines until More opens it whole.
    folded = notice.bounding_box()
    assert folded is not None and folded["height"] < 170, folded
    shot(page, shots, "retrain-04-outcome-cover-390")
    page.click("#retrain-notice .notice-more")
    opened = notice.bounding_box()
    assert opened is not None and opened["height"] >= folded["height"], (opened, folded)
    assert page.locator("#retrain-notice .notice-more").get_attribute("aria-expanded") == "true"
    shot(page, shots, "retrain-04b-outcome-cover-390-open")
    # The Models screen keeps the history: the first model and the retrained one.
    page.goto(f"{service.url}/#/p/{pid}/models")
    page.locator("#next-training").wait_for()
    versions = api(page, service, "GET", f"/projects/{pid}/models")
    assert len([v for v in versions if v["kind"] == "seafeats"]) == 2
    shot(page, shots, "retrain-05-models-390", full=True)
    said = review_and_save(page, service, pid, ids[2])
    assert "more reviewed image" in said or said.startswith("Retraining"), said
    shot(page, shots, "retrain-06-review-next-390")
    # By hand: the review screen offers Retrain now where the person works.
    api(page, service, "PUT", f"/projects/{pid}/retraining-policy", data={"mode": "manual"})
    said = review_and_save(page, service, pid, ids[3])
    assert "by hand" in said and page.locator("#retrain-now").is_visible()
    shot(page, shots, "retrain-07-review-by-hand-390")
    page.click("#retrain-now")
    page.wait_for_selector("#retrain-next[data-state='running']")
