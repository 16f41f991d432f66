"""The review screen's two new sayings, in a real browser against a real service: a photo
set aside for scoring is marked ("For scoring: not used to train") in the queue's
reasons and above the photo, and the queue puts one first; the "Accept cells >= t"
card says before anything is accepted how many cells it would take and how many of
them are expected to be wrong (the sum of 1 - p over them), and then takes exactly
those. Screenshots at 1440x900 and 390x844 under /tmp/shots/review-scoring."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import pytest
from PIL import Image as PILImage
from sqlalchemy.orm import Session

from app.db import create_db_engine
from app.models import load_all_models
from app.modelversions.models import ModelVersion
from app.predictions.models import Prediction
from tests.frontend.conftest import SIZES, sign_in, sized_context_page
from tests.frontend.server import EMAIL, PASSWORD, Service
from tests.frontend.test_survey_loop import api
from tests.frontend.test_uploads_reports import assert_fits

pytestmark = [pytest.mark.browser, pytest.mark.timeout(300)]

SHOTS = Path("/tmp/shots/review-scoring")
ROWS, COLS = 4, 6
# Per image: 12 cells at 95 %, 6 at 85 %, 6 at 60 % (the calibrated confidence stored).
CONFIDENCES = [0.95] * 12 + [0.85] * 6 + [0.6] * 6
IMAGES = 8


def _photo(n: int) -> bytes:
    out = io.BytesIO()
    PILImage.new("RGB", (120, 80), (n * 23 % 256, 90 + n * 7 % 100, 120)).save(out, format="PNG")
    return out.getvalue()


def _probs(k: int) -> list[list[list[float]]]:
    """A 4 x 6 grid of class probabilities: cell i says class (i + k) % 4 at CONFIDENCES[i]."""
    grid = []
    for r in range(ROWS):
        row = []
        for c in range(COLS):
            i = r * COLS + c
            p = CONFIDENCES[i]
            row.append([p if cls == (i + k) % 4 else (1 - p) / 3 for cls in range(4)])
        grid.append(row)
    return grid


def _seed(page: Any, service: Service) -> int:
    body = {"name": "Moreton Bay scoring", "grid_rows": ROWS, "grid_cols": COLS}
    pid = int(api(page, service, "POST", "/projects", data=body)["id"])
    ids = []
    for n in range(IMAGES):
        photo = {"name": f"IMG_{n:04d}.png", "mimeType": "image/png", "buffer": _photo(n)}
        out = api(page, service, "POST", f"/projects/{pid}/images", multipart={"files": photo})
        ids.append(int(out["files"][0]["image_id"]))
    # Predictions come from the workers; written here as a calibrated active SeaFeats would.
    load_all_models()
    engine = create_db_engine(f"sqlite:///{service.root / 'seagrass.db'}")
    with Session(engine) as session:
        version = ModelVersion(
            project_id=pid,
            kind="seafeats",
            status="active",
            classes=["Background", "Ferny", "Rounded", "Strappy"],
            metrics={"calibration": {"checked": True, "temperature": 1.3, "cells": 96,
                                     "images": 2, "ece": 0.03, "ece_before": 0.08}},
        )  # fmt: skip
        session.add(version)
        session.flush()
        for k, image_id in enumerate(ids):
            probs = _probs(k)
            labels = [[max(range(4), key=lambda x: cell[x]) for cell in row] for row in probs]
            session.add(Prediction(image_id=image_id, model_version_id=version.id, rows=ROWS,
                                   cols=COLS, probs=probs, labels=labels,
                                   uncertainty=0.3 + 0.05 * k, margin=0.5))  # fmt: skip
        session.commit()
    engine.dispose()
    return pid


def _set_threshold(page: Any, percent: int) -> None:
    page.evaluate(
        """(v) => { const s = document.querySelector('#threshold'); s.value = String(v);
        s.dispatchEvent(new Event('input', { bubbles: true })); }""",
        percent,
    )


def test_scoring_mark_and_accept_preview(browser: Any, service: Service) -> None:
    SHOTS.mkdir(parents=True, exist_ok=True)
    with sized_context_page(browser, SIZES[0], device_scale_factor=1, bypass_csp=True) as (
        page,
        console,
    ):
        sign_in(page, service, EMAIL, PASSWORD)
        state = _desktop(page, service)
        assert not console.unexpected(), console.errors
    with sized_context_page(
        browser, SIZES[1], device_scale_factor=1, bypass_csp=True, is_mobile=True,
        has_touch=True, storage_state=state["storage"],
    ) as (small, console):  # fmt: skip
        _phone(small, service, state["pid"], state["head"])
        assert not console.unexpected(), console.errors


def _desktop(page: Any, service: Service) -> dict[str, Any]:
    """The queue's head marked for scoring, the accept preview and what Accept then
    does, at 1440 px; what the phone part needs."""
    pid = _seed(page, service)
    queue = api(page, service, "GET", f"/projects/{pid}/review-queue")
    flags = [item["for_scoring"] for item in queue["items"]]
    # 8 photos: at least 2 set aside for scoring, at places 1 and 5 of the queue.
    assert queue["for_scoring"] >= 2 and flags[0] and flags[4], flags
    head = queue["items"][0]["image_id"]
    other = next(item["image_id"] for item in queue["items"] if not item["for_scoring"])

    # No image named: the queue's head opens, and it is the one set aside for scoring.
    page.goto(f"{service.url}/#/p/{pid}/review")
    page.wait_for_selector(f"#grid-canvas[data-ready='1'][data-image='{head}']")
    note = page.locator("#for-scoring")
    assert note.is_visible() and "For scoring: not used to train" in note.inner_text()
    page.wait_for_selector("#queue-reasons [data-reason='for_scoring']")
    assert "for scoring" in page.inner_text("#queue-reasons")

    # The preview at the default 80 %: 18 cells (75 %), 0.6 + 0.9 = 1.5 expected errors.
    preview = page.locator("#accept-preview")
    assert preview.inner_text() == "Accept ≥ 80%: 18 cells (75%), expected errors about 2 cells."
    _set_threshold(page, 90)
    assert preview.inner_text() == "Accept ≥ 90%: 12 cells (50%), expected errors about 1 cell."
    # A note that does not apply (here: "cannot be mapped") leaves no "null" behind.
    assert not page.evaluate(
        """() => [...document.querySelectorAll('*')].some(e => [...e.childNodes]
          .some(n => n.nodeType === 3 && n.textContent.trim() === 'null'))"""
    )
    page.screenshot(path=str(SHOTS / "review-scoring-desktop.png"))
    page.locator("#accept-preview").scroll_into_view_if_needed()
    page.wait_for_timeout(200)
    page.screenshot(path=str(SHOTS / "review-accept-preview-desktop.png"))
    page.click("#accept-above")
    page.wait_for_selector("text=Accepted 12 cells")
    # Accepted cells are reviewed now: nothing left at 90 %, and the line says so.
    assert preview.inner_text() == "Accept ≥ 90%: no unreviewed cell is that sure."
    _set_threshold(page, 80)
    assert preview.inner_text().startswith("Accept ≥ 80%: 6 cells (25%)")
    page.keyboard.press("Control+z")
    page.wait_for_timeout(100)
    assert preview.inner_text().startswith("Accept ≥ 80%: 18 cells")
    # The human layer has nothing to accept: no preview.
    page.click("button[data-source='human']")
    assert not preview.is_visible()

    # A photo that trains carries no mark.
    page.goto(f"{service.url}/#/p/{pid}/review/{other}")
    page.wait_for_selector(f"#grid-canvas[data-ready='1'][data-image='{other}']")
    page.wait_for_timeout(300)
    assert page.locator("#for-scoring").count() == 0
    assert page.locator("#queue-reasons [data-reason='for_scoring']").count() == 0

    return {"pid": pid, "head": head, "storage": page.context.storage_state()}


def _phone(small: Any, service: Service, pid: int, head: int) -> None:
    """The same photo at 390 px: the mark and the preview fit the phone's width."""
    small.goto(f"{service.url}/#/p/{pid}/review/{head}")
    small.wait_for_selector(f"#grid-canvas[data-ready='1'][data-image='{head}']")
    small.wait_for_selector("#queue-reasons [data-reason='for_scoring']")
    small.wait_for_timeout(300)
    assert small.locator("#for-scoring").is_visible()
    assert_fits(small)
    small.screenshot(path=str(SHOTS / "review-scoring-phone.png"))
    small.locator("#accept-preview").scroll_into_view_if_needed()
    small.wait_for_timeout(200)
    small.screenshot(path=str(SHOTS / "review-accept-preview-phone.png"))
