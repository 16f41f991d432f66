"""The whole survey loop in a real browser against a real service and worker.

Sign in, create a project, upload a folder (one corrupt file, one failed batch retried),
tag with the keyboard, run pseudo-labels, training and prediction from the UI, promote a
model, review and paint cells (saved, reloaded, checked through the API), merge after a
409, the cover report; then the review timings on a 4624x2600 photo, keyboard
reachability and console errors. The tests run in order and share one page.
"""

from __future__ import annotations

import io
import json
import time
from pathlib import Path
from typing import Any

import pytest

from app.projects.models import DEFAULT_CLASSES, DEFAULT_COLS, DEFAULT_ROWS
from ml.clip.prompts import SEAGRASS_PROMPTS
from ml.grid import MAX_GRID
from tests.frontend.conftest import Console
from tests.frontend.server import EMAIL, PASSWORD, Service

pytestmark = [pytest.mark.browser, pytest.mark.timeout(300)]

CLASSES = ["Background", "Ferny", "Rounded", "Strappy"]
ROWS, COLS = 5, 8
STATE: dict[str, Any] = {}


def shot(page: Any, shots: Path, name: str, *, full: bool = False) -> None:
    page.wait_for_timeout(150)  # let the last frame and transitions settle
    page.screenshot(path=str(shots / f"{name}.png"), full_page=full)


def csrf(page: Any) -> str:
    for cookie in page.context.cookies():
        if "csrf" in cookie["name"]:
            return str(cookie["value"])
    raise AssertionError("no CSRF cookie after signing in")


def api(page: Any, service: Service, method: str, path: str, **kwargs: Any) -> Any:
    headers = kwargs.pop("headers", {})
    if method != "GET":
        headers["X-CSRF-Token"] = csrf(page)
    res = page.request.fetch(
        f"{service.url}/api/v1{path}", method=method, headers=headers, **kwargs
    )
    assert res.ok, f"{method} {path}: {res.status} {res.text()[:300]}"
    return res.json() if res.status != 204 else None


def wait_job(page: Any, kind_label: str, timeout_s: float = 120) -> dict[str, Any]:
    """Wait on the jobs screen until the newest job card finishes; return its text."""
    card = page.locator(f"article.job:has(.title:has-text('{kind_label}'))").first
    card.wait_for()
    deadline = time.monotonic() + timeout_s
    seen_progress = set()
    while time.monotonic() < deadline:
        badge = card.locator(".badge").first.inner_text().lower()
        seen_progress.add(card.locator("[role=progressbar]").get_attribute("aria-valuenow"))
        if badge in ("succeeded", "failed", "cancelled"):
            return {
                "state": badge,
                "text": card.inner_text(),
                "progress": seen_progress,
            }
        page.wait_for_timeout(250)
    raise AssertionError(f"{kind_label} did not finish in {timeout_s} s: {card.inner_text()}")


def start_job(page: Any, action: str, fields: dict[str, str] | None = None) -> str:
    # The per-step cards sit under Train, in a disclosure for experts.
    expert = page.locator("details.expert").first
    if not expert.evaluate("e => e.open"):
        expert.locator("summary").click()
    page.click(f"button[data-action={action}]")
    dialog = page.locator("dialog[open]")
    dialog.wait_for()
    summary = dialog.inner_text()
    for selector, value in (fields or {}).items():
        element = dialog.locator(selector)
        if element.evaluate("e => e.tagName") == "SELECT":
            element.select_option(value)
        else:
            element.fill(value)
    dialog.get_by_role("button", name="Start job").click()
    page.wait_for_url("**/jobs")
    return str(summary)


# ---------------------------------------------------------------- the loop


def test_sign_in(page: Any, service: Service, shots: Path, console: Console) -> None:
    page.goto(f"{service.url}/")
    page.wait_for_selector("#email")
    shot(page, shots, "01-sign-in")
    page.fill("#email", EMAIL)
    page.fill("#password", "not the password")
    console.allowed.append("status of 401")  # the wrong password, on purpose
    page.click("form button[type=submit]")
    page.wait_for_selector(".error-box:not([hidden]):has-text('Wrong email or password')")
    page.fill("#password", PASSWORD)
    page.click("form button[type=submit]")
    page.wait_for_selector("text=No projects yet")
    shot(page, shots, "02-projects-empty")


def test_create_project(page: Any, service: Service, shots: Path) -> None:
    page.click("text=New project")
    page.wait_for_selector("#p-name")
    page.fill("#p-name", "Moreton Bay winter survey")
    page.fill("#p-desc", "Towed camera transects, June 2024")
    codes = page.locator("#class-list .chip").all_inner_texts()
    assert codes == ["B", "F", "R", "S"]
    # The form's defaults and limits are the server's tables (GET /ui-config).
    colours = page.eval_on_selector_all(
        "#class-list input[type=color]", "els => els.map((e) => e.value.toUpperCase())"
    )
    assert colours == [c["colour"].upper() for c in DEFAULT_CLASSES]
    assert page.get_attribute("#p-rows", "max") == page.get_attribute("#p-cols", "max")
    assert page.get_attribute("#p-rows", "max") == str(MAX_GRID)
    assert (page.input_value("#p-rows"), page.input_value("#p-cols")) == (
        str(DEFAULT_ROWS),
        str(DEFAULT_COLS),
    )
    assert page.input_value("#prompts-seagrass").splitlines() == list(SEAGRASS_PROMPTS)
    shot(page, shots, "03-project-new", full=True)
    page.click("form button[type=submit]")
    page.wait_for_selector("#dropzone")
    projects = api(page, service, "GET", "/projects")
    assert [p["name"] for p in projects] == ["Moreton Bay winter survey"]
    STATE["pid"] = projects[0]["id"]
    # This survey trains by hand: its later steps count the versions each training makes.
    api(
        page, service, "PUT", f"/projects/{STATE['pid']}/retraining-policy", data={"mode": "manual"}
    )
    assert [c["name"] for c in projects[0]["classes"]] == CLASSES


def test_upload_folder_with_corrupt_file_and_retry(
    page: Any, service: Service, shots: Path, console: Console, tmp_path_factory: Any
) -> None:
    from ml.synthetic import make_survey

    root = tmp_path_factory.mktemp("survey")
    survey = make_survey(root, images=8, seed=3, rows=ROWS, cols=COLS, cell_size=(32, 24))
    folder = survey.root
    (folder / "Ferny" / "broken.jpg").write_bytes(
        b"\xff\xd8\xff\xe0\x00\x10JFIF\x00" + b"\x13" * 300
    )
    sites = ["North bank", "South channel"]
    rows = ["filename,site,depth"] + [
        f"{Path(k).name},{sites[i % 2]},{2 + i * 0.5}" for i, k in enumerate(survey.image_keys)
    ]
    (folder / "metadata.csv").write_text("\n".join(rows) + "\n")
    STATE["truth_labels"] = {
        Path(k).name: CLASSES.index(Path(k).parent.name) for k in survey.image_keys
    }

    # Batches of 3 files; the second batch's request is cut off once.
    page.evaluate("window.__seagrassUploadBatchFiles = 3")
    sent: list[int] = []

    def route(r: Any) -> None:
        sent.append(r.request.post_data_buffer.count(b'name="files"'))
        if len(sent) == 2:
            r.abort()
        else:
            r.continue_()

    # The upload keeps two batches in flight: the second is sent before the first ends.
    traffic: list[str] = []

    def uploads(request: Any) -> bool:
        return request.method == "POST" and request.url.endswith("/images")

    page.on("request", lambda r: traffic.append("sent") if uploads(r) else None)
    for event in ("requestfinished", "requestfailed"):
        page.on(event, lambda r: traffic.append("ended") if uploads(r) else None)
    console.allowed.append("net::ERR_FAILED")
    page.route("**/api/v1/projects/*/images", route)
    page.set_input_files("#dir-input", str(folder))
    page.wait_for_selector("#csv-name:has-text('metadata.csv')")
    assert page.locator(".upload-item").count() == 9
    # The folders are class names, so folder-as-tag is on; this test tags by keyboard.
    assert page.is_checked("#folder-tags")
    page.uncheck("#folder-tags")
    page.click("#start-upload")
    page.wait_for_selector("#retry-failed:not([hidden])", timeout=30_000)
    assert page.locator(".upload-item.failed").count() == 3
    assert traffic[:2] == ["sent", "sent"], traffic
    before = list(sent)
    page.click("#retry-failed")
    page.wait_for_function(
        "!document.querySelector('#upload-summary').textContent.match(/uploading|waiting|failed/)"
    )
    page.unroute("**/api/v1/projects/*/images")
    # Only the failed batch went again: nothing that was stored was sent twice.
    assert sent[len(before) :] == [3], (before, sent)
    assert sum(sent) == 9 + 3
    rejected = page.locator(".upload-item.rejected")
    assert rejected.count() == 1
    assert rejected.get_attribute("data-file") == "broken.jpg"
    assert rejected.locator(".why").inner_text().strip(), "the rejection reason is shown"
    assert page.locator(".upload-item.stored").count() == 8
    shot(page, shots, "04-upload", full=True)
    images = api(page, service, "GET", f"/projects/{STATE['pid']}/images")["items"]
    assert len(images) == 8
    assert {i["site"] for i in images} == set(sites)


def test_tag_with_keyboard(page: Any, service: Service, shots: Path) -> None:
    pid = STATE["pid"]
    page.click("a[data-nav=gallery]")
    page.wait_for_selector(".tile")
    page.select_option("#f-sort", "filename")
    page.wait_for_timeout(100)
    names = page.evaluate(
        """[...document.querySelectorAll('.tile:not([hidden])')]
            .sort((a, b) => a.dataset.index - b.dataset.index)
            .map(t => t.querySelector('.fname').textContent)"""
    )
    assert names == sorted(names)
    page.locator(".tile[data-index='0']").click()
    truth = STATE["truth_labels"]
    # Keys 1..N tag the focused image and move on to the next.
    for name in names[:6]:
        page.keyboard.press(str(truth[name] + 1))
    page.wait_for_timeout(300)
    # Multi-select with Shift+Arrow, then a bulk tag from the toolbar.
    page.keyboard.press("Shift+ArrowRight")
    bulk_name = CLASSES[truth[names[6]]]
    page.locator(f"button[data-bulk='{truth[names[6]]}']").click()
    page.wait_for_selector(f"text=Tagged 2 images as {bulk_name}")
    # Fix the last one with its key (focus is on it after the selection).
    page.locator("#gallery-grid").focus()
    page.keyboard.press("Escape")
    page.keyboard.press(str(truth[names[7]] + 1))
    page.wait_for_timeout(400)
    items = api(page, service, "GET", f"/projects/{pid}/images")["items"]
    got = {i["original_filename"]: i["label"] for i in items}
    assert got == truth
    assert page.locator(".tile .labelchip:has-text('untagged')").count() == 0
    shot(page, shots, "05-gallery")
    STATE["image_ids"] = {i["original_filename"]: i["id"] for i in items}


def test_jobs_pseudo_label_train_predict(page: Any, service: Service, shots: Path) -> None:
    pid = STATE["pid"]
    page.click("a[data-nav=jobs]")
    page.wait_for_selector("#live-state:has-text('live')")
    summary = start_job(page, "pseudo_label", {"#job-patch_size": "32"})
    assert "8 tagged images of 8" in summary and "5 \u00d7 8" in summary
    result = wait_job(page, "CLIP pseudo-labels")
    assert result["state"] == "succeeded", result["text"]

    start_job(
        page, "train_seafeats", {"#job-epochs": "1", "#job-patch_size": "32", "#job-init": "random"}
    )
    page.wait_for_timeout(600)
    shot(page, shots, "06-jobs-running")
    result = wait_job(page, "Train SeaFeats")
    assert result["state"] == "succeeded", result["text"]

    start_job(page, "train_seaclip", {"#job-epochs": "1", "#job-patch_size": "32"})
    result = wait_job(page, "Train SeaCLIP")
    assert result["state"] == "succeeded", result["text"]

    # Cancel a long job while it runs, then retry it and cancel the retry while queued.
    start_job(page, "pretrain_simclr", {"#job-epochs": "200", "#job-patch_size": "32"})
    card = page.locator("article.job:has(.title:has-text('SimCLR'))").first
    card.locator(".badge:has-text('running')").wait_for(timeout=60_000)
    card.get_by_role("button", name="Cancel").click()
    card.locator(".badge:has-text('cancelled')").wait_for(timeout=60_000)
    shot(page, shots, "06b-jobs-cancelled")
    card.get_by_role("button", name="Retry").click()
    retry = page.locator("article.job:has(.title:has-text('SimCLR'))").first
    page.wait_for_function("document.querySelectorAll('article.job .title').length >= 5")
    retry.get_by_role("button", name="Cancel").click()
    retry.locator(".badge:has-text('cancelled')").wait_for(timeout=60_000)
    jobs = api(page, service, "GET", f"/projects/{pid}/jobs")["items"]
    simclr = [j for j in jobs if j["kind"] == "pretrain_simclr"]
    assert [j["state"] for j in simclr] == ["cancelled", "cancelled"]
    assert simclr[0]["retry_of"] == simclr[1]["id"]

    versions = api(page, service, "GET", f"/projects/{pid}/models")
    assert {v["kind"] for v in versions} >= {"seafeats", "seaclip"}
    STATE["versions"] = versions


def test_models_promote_and_predict(page: Any, service: Service, shots: Path) -> None:
    pid = STATE["pid"]
    seafeats = next(v for v in STATE["versions"] if v["kind"] == "seafeats")
    seaclip = next(v for v in STATE["versions"] if v["kind"] == "seaclip")
    page.click("a[data-nav=models]")
    page.wait_for_selector(".version")
    # The project's first model was promoted by the service itself (and predicted with).
    page.click(f".version[data-version='{seafeats['id']}']")
    page.wait_for_selector(f"#d-title:has-text('SeaFeats #{seafeats['id']}')")
    # Photos set aside for scoring (2 at least of 8) are never trained on, by their tags
    # either; the summary says how many.
    ts = api(page, service, "GET", f"/projects/{pid}/models/{seafeats['id']}")["training_set"]
    aside = ts["set_aside_for_scoring"]
    assert aside >= 2 and ts["num_images"] == 8 - aside, ts
    page.wait_for_selector(
        f"#training-summary:has-text('{8 - aside} tagged images (not the {aside} photos set "
        "aside for scoring)')"
    )
    assert "automatically" in page.locator("#version-note").inner_text()
    # The first SeaCLIP model became active by itself too: the two serve as an ensemble.
    page.click(f".version[data-version='{seaclip['id']}']")
    page.wait_for_selector(f"#d-title:has-text('SeaCLIP #{seaclip['id']}')")
    page.wait_for_selector("#promote:text-is('Active')")
    assert "automatically" in page.locator("#version-note").inner_text()
    active = {
        v["kind"]: v["id"]
        for v in api(page, service, "GET", f"/projects/{pid}/models")
        if v["status"] == "active"
    }
    assert active == {"seafeats": seafeats["id"], "seaclip": seaclip["id"]}
    shot(page, shots, "07-models", full=True)

    summary = start_job(page, "predict")
    assert f"SeaCLIP #{seaclip['id']}) (serving)" in summary and "all 8 images" in summary
    assert wait_job(page, "Predict")["state"] == "succeeded"
    shot(page, shots, "08-jobs-done", full=True)

    # An ensemble of the two, predicted with from its own page.
    page.click("a[data-nav=models]")
    page.wait_for_selector(".version")
    page.click("#make-ensemble")
    page.locator("dialog[open]").get_by_role("button", name="Create ensemble").click()
    page.wait_for_selector("#d-title:has-text('Ensemble')")
    page.click("#predict-with")
    page.locator("dialog[open]").get_by_role("button", name="Start prediction").click()
    page.wait_for_url("**/jobs")
    assert wait_job(page, "Predict")["state"] == "succeeded"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        jobs = api(page, service, "GET", f"/projects/{pid}/jobs")["items"]
        if all(j["state"] in ("succeeded", "failed", "cancelled") for j in jobs):
            break
        page.wait_for_timeout(300)
    kinds = {v["id"]: v["kind"] for v in api(page, service, "GET", f"/projects/{pid}/models")}
    preds = api(page, service, "GET", f"/projects/{pid}/predictions", params={"limit": 1000})
    assert {kinds[p["model_version_id"]] for p in preds} == {"seafeats", "seaclip", "ensemble"}


def test_review_paint_save_reload(page: Any, service: Service, shots: Path) -> None:
    pid = STATE["pid"]
    image_id = STATE["image_ids"][sorted(STATE["image_ids"])[1]]
    page.goto(f"{service.url}/#/p/{pid}/review/{image_id}")
    page.wait_for_selector("#grid-canvas[data-ready='1']")
    for source in ("seafeats", "seaclip", "ensemble"):
        assert page.locator(f"[data-source={source}]").is_enabled(), source
    page.click("[data-source=seafeats]")
    box = page.locator("#grid-canvas").bounding_box()
    cw, ch = box["width"] / COLS, box["height"] / ROWS

    def centre(r: int, c: int) -> tuple[float, float]:
        return box["x"] + (c + 0.5) * cw, box["y"] + (r + 0.5) * ch

    page.keyboard.press("2")  # Ferny
    assert page.locator(".class-btn[data-class='1']").get_attribute("aria-checked") == "true"
    # Drag across the whole first row.
    page.mouse.move(*centre(0, 0))
    page.mouse.down()
    page.mouse.move(*centre(0, COLS - 1), steps=12)
    page.mouse.up()
    assert page.locator("#review-progress").inner_text().startswith(f"{COLS} of 40")
    # One click on row 2, then undo and redo it.
    page.keyboard.press("4")
    page.mouse.click(*centre(2, 3))
    assert page.locator("#review-progress").inner_text().startswith(f"{COLS + 1} of 40")
    page.keyboard.press("Control+z")
    assert page.locator("#review-progress").inner_text().startswith(f"{COLS} of 40")
    page.keyboard.press("Control+Shift+z")
    assert page.locator("#review-progress").inner_text().startswith(f"{COLS + 1} of 40")
    shot(page, shots, "09a-review-partly")
    # Accept the model for every other cell above 0 % (i.e. all).
    page.click("#accept-all")
    assert page.locator("#review-progress").inner_text().startswith("40 of 40")
    page.mouse.move(*centre(3, 5))
    page.wait_for_selector("#hovercard:not([hidden])")
    assert "SeaFeats" in page.locator("#hovercard").inner_text()
    shot(page, shots, "09-review")
    page.keyboard.press("Control+s")
    page.wait_for_selector("#save-state:has-text('Saved')")
    cells = api(page, service, "GET", f"/images/{image_id}/cells")
    by_cell = {(c["row"], c["col"]): c["label"] for c in cells["cells"]}
    assert len(by_cell) == 40
    assert all(by_cell[(0, c)] == 1 for c in range(COLS))
    assert by_cell[(2, 3)] == 3
    page.reload()
    page.wait_for_selector("#grid-canvas[data-ready='1']")
    assert page.locator("#review-progress").inner_text().startswith("40 of 40")
    assert page.locator("#save-state").inner_text() == "Saved"
    # Next and previous image by key.
    page.keyboard.press("n")
    page.wait_for_function(f"!location.hash.endsWith('/review/{image_id}')")
    page.wait_for_selector(f"#grid-canvas[data-ready='1']:not([data-image='{image_id}'])")
    page.wait_for_selector("#position:not(:empty)")  # next/previous are wired
    page.keyboard.press("p")
    page.wait_for_function(f"location.hash.endsWith('/review/{image_id}')")
    # The new screen's canvas, not the previous image's one still on the page.
    page.wait_for_selector(f"#grid-canvas[data-ready='1'][data-image='{image_id}']")
    page.wait_for_selector("#position:not(:empty)")
    STATE["review_image"] = image_id


def test_review_conflict_merge(page: Any, service: Service, shots: Path, console: Console) -> None:
    image_id = STATE["review_image"]
    box = page.locator("#grid-canvas").bounding_box()
    cw, ch = box["width"] / COLS, box["height"] / ROWS
    # Mine: Rounded, unless the accepted model label there already is Rounded.
    before = {
        (c["row"], c["col"]): c["label"]
        for c in api(page, service, "GET", f"/images/{image_id}/cells")["cells"]
    }
    mine = 2 if before[(4, 0)] != 2 else 3
    page.keyboard.press(str(mine + 1))
    page.mouse.click(box["x"] + 0.5 * cw, box["y"] + 4.5 * ch)  # cell (4, 0)
    page.wait_for_selector("#save-state:has-text('1 unsaved change')")
    # Meanwhile another reviewer changes cells (4, 0) and (4, 7).
    state = api(page, service, "GET", f"/images/{image_id}/cells")
    base = {(c["row"], c["col"]): c["label"] for c in state["cells"]}
    theirs_40 = next(x for x in range(4) if x not in (base[(4, 0)], mine))
    theirs_47 = (base[(4, 7)] + 1) % 4
    api(
        page,
        service,
        "PUT",
        f"/images/{image_id}/cells",
        data=json.dumps(
            {
                "base_version": state["version"],
                "cells": [
                    {"row": 4, "col": 0, "label": theirs_40},
                    {"row": 4, "col": 7, "label": theirs_47},
                ],
            }
        ),
        headers={"Content-Type": "application/json"},
    )
    console.allowed.append("status of 409")  # the stale save, on purpose
    page.click("#save")
    dialog = page.locator("dialog[open]")
    dialog.wait_for()
    # The change came from this same user (the test's own API calls): another tab.
    assert "You saved this image in another tab or window" in dialog.inner_text()
    assert dialog.locator("table tbody tr").count() == 1  # the one conflicting cell
    shot(page, shots, "10-review-merge")
    dialog.locator("select").select_option("mine")
    dialog.get_by_role("button", name="Merge and save").click()
    page.wait_for_selector("#save-state:has-text('Saved')")
    cells = api(page, service, "GET", f"/images/{image_id}/cells")
    by_cell = {(c["row"], c["col"]): c["label"] for c in cells["cells"]}
    assert by_cell[(4, 0)] == mine, "mine kept where I chose mine"
    assert by_cell[(4, 7)] == theirs_47, "their non-conflicting change taken"


def test_project_settings_and_cover(page: Any, service: Service, shots: Path) -> None:
    page.goto(f"{service.url}/#/projects")
    page.wait_for_selector(".project-card")
    shot(page, shots, "02b-projects")
    page.click(".project-card")
    page.wait_for_selector(".tile")
    page.click("a[data-nav=settings]")
    page.wait_for_selector("#sec-members")
    page.wait_for_selector(".member-row")
    shot(page, shots, "11-settings", full=True)
    page.click("a[data-nav=cover]")
    page.wait_for_selector(".chart svg rect")
    text = page.locator("main").inner_text()
    assert "North bank" in text and "South channel" in text
    assert page.locator(".page-head a[href$='/exports/cover-sites']").count() == 1
    assert page.locator("#export-list a[data-export='cover-sites']").count() == 1
    shot(page, shots, "12-cover", full=True)


def test_review_timings_on_a_4624x2600_photo(page: Any, service: Service, shots: Path) -> None:
    from PIL import Image, ImageFilter

    pid = STATE["pid"]
    small = Image.effect_noise((578, 325), 60).convert("RGB").filter(ImageFilter.GaussianBlur(2))
    big = small.resize((4624, 2600), Image.Resampling.BICUBIC)
    buffer = io.BytesIO()
    big.save(buffer, format="JPEG", quality=85)
    res = api(
        page,
        service,
        "POST",
        f"/projects/{pid}/images",
        multipart={
            "files": {
                "name": "DSC_4624x2600.jpg",
                "mimeType": "image/jpeg",
                "buffer": buffer.getvalue(),
            }
        },
    )
    image_id = res["files"][0]["image_id"]
    assert image_id, res
    page.goto(f"{service.url}/#/p/{pid}/gallery")
    page.wait_for_selector(".tile")
    page.evaluate(f"location.hash = '#/p/{pid}/review/{image_id}'")
    page.wait_for_selector("#grid-canvas[data-ready='1']")
    marks = page.evaluate("window.__seagrassPerf.marks")
    interactive_ms = marks["review:interactive"] - marks["review:open"]
    page.wait_for_function(
        "window.__seagrassPerf.marks['review:photo'] !== undefined", timeout=20_000
    )
    photo_ms = page.evaluate(
        "window.__seagrassPerf.marks['review:photo'] - window.__seagrassPerf.marks['review:open']"
    )
    box = page.locator("#grid-canvas").bounding_box()
    cw, ch = box["width"] / COLS, box["height"] / ROWS
    page.keyboard.press("4")
    page.evaluate(
        "window.__seagrassPerf.paintFrames.length = 0; window.__seagrassPerf.drawMs.length = 0"
    )
    # 40 cells in one serpentine stroke, one pointer event per cell.
    path = [(r, c if r % 2 == 0 else COLS - 1 - c) for r in range(ROWS) for c in range(COLS)]
    page.mouse.move(box["x"] + 0.5 * cw, box["y"] + 0.5 * ch)
    page.mouse.down()
    for r, c in path:
        page.mouse.move(box["x"] + (c + 0.5) * cw, box["y"] + (r + 0.5) * ch)
    page.mouse.up()
    page.wait_for_timeout(100)
    frames = page.evaluate("window.__seagrassPerf.paintFrames.slice()")
    draws = page.evaluate("window.__seagrassPerf.drawMs.slice()")
    assert page.locator("#review-progress").inner_text().startswith("40 of 40")
    frames_sorted = sorted(frames)
    p95 = frames_sorted[int(0.95 * (len(frames_sorted) - 1))] if frames else float("nan")
    print(
        f"\nREVIEW TIMINGS (4624x2600 photo, {ROWS}x{COLS} grid, headless chromium): "
        f"open -> interactive grid {interactive_ms:.0f} ms; open -> display photo shown "
        f"{photo_ms:.0f} ms; painting 40 cells: {len(frames)} frames, frame time "
        f"(input -> repaint done) mean {sum(frames) / max(1, len(frames)):.2f} ms, "
        f"p95 {p95:.2f} ms, "
        f"max {max(frames or [float('nan')]):.2f} ms; canvas work per frame max "
        f"{max(draws or [float('nan')]):.2f} ms"
    )
    (shots.parent / "review-timings.json").write_text(
        json.dumps(
            {
                "interactive_ms": interactive_ms,
                "photo_ms": photo_ms,
                "paint_frames_ms": frames,
                "draw_ms": draws,
            }
        )
    )
    shot(page, shots, "13-review-4624x2600")
    page.keyboard.press("Control+s")
    page.wait_for_selector("#save-state:has-text('Saved')")


def test_models_evaluate_heatmap(page: Any, service: Service, shots: Path) -> None:
    """The 4624x2600 photo was never trained on: its reviewed cells are held out."""
    pid = STATE["pid"]
    seafeats = next(v for v in STATE["versions"] if v["kind"] == "seafeats")
    page.goto(f"{service.url}/#/p/{pid}/models")
    page.click(f".version[data-version='{seafeats['id']}']")
    page.wait_for_selector(f"#d-title:has-text('SeaFeats #{seafeats['id']}')")
    page.click("#evaluate")
    page.locator("dialog[open]").get_by_role("button", name="Start evaluation").click()
    page.wait_for_url("**/jobs")
    result = wait_job(page, "Evaluate model")
    assert result["state"] == "succeeded", result["text"]
    page.click("a[data-nav=models]")
    page.click(f".version[data-version='{seafeats['id']}']")
    page.wait_for_selector("#confusion rect")
    assert page.locator("#confusion rect").count() == len(CLASSES) ** 2
    assert page.locator("#metrics-table tbody tr").count() == len(CLASSES)
    shot(page, shots, "14-models-metrics", full=True)


# ---------------------------------------------------------------- the human in the loop


def test_review_follows_the_review_queue(page: Any, service: Service, shots: Path) -> None:
    """The gallery's queue button opens the queue's head; next follows the API's ranking;
    the reasons and the top uncertain cells (an orange outline) are shown."""
    pid = STATE["pid"]
    queue = api(page, service, "GET", f"/projects/{pid}/review-queue", params={"limit": 200})
    ids = [it["image_id"] for it in queue["items"]]
    assert len(ids) >= 3, queue
    page.goto(f"{service.url}/#/p/{pid}/gallery")
    page.wait_for_selector(f"#open-queue:has-text('Review queue · {queue['total']}')")
    page.click("#open-queue")
    for k, image_id in enumerate(ids[:3]):
        if k:
            page.keyboard.press("n")
        page.wait_for_function(f"location.hash.endsWith('/review/{image_id}')")
        page.wait_for_selector(f"#position:has-text('Queue {k + 1} / {len(ids)}')")
        item = queue["items"][k]
        page.wait_for_selector("#queue-reasons .chip.reason")
        codes = page.locator("#queue-reasons .chip.reason").evaluate_all(
            "els => els.map(e => e.dataset.reason || '')"
        )
        assert codes == ([r["code"] for r in item["reasons"]] or [""]), (codes, item)
        if k == 0:
            first = item
            shot(page, shots, "16-review-queue")
    texts = {
        "for_scoring": "for scoring: not used to train",
        "contradicts_label": "contradicts its label",
        "models_disagree": f"models disagree on {first['disagreements']} cell",
        "uncertain": "uncertain",
    }
    # Back to the head: every reason in words, the outlined cells named and drawn.
    page.keyboard.press("p")
    page.wait_for_selector("#position:has-text('Queue 2 /')")
    page.keyboard.press("p")
    page.wait_for_function(f"location.hash.endsWith('/review/{ids[0]}')")
    page.wait_for_selector("#position:has-text('Queue 1 /')")
    page.wait_for_selector("#queue-cells")
    reasons = page.locator("#queue-reasons").inner_text()
    for r in first["reasons"]:
        assert texts[r["code"]] in reasons, (reasons, r)
    cell = first["cells"][0]
    assert f"R{cell['row'] + 1} C{cell['col'] + 1}" in page.locator("#queue-cells").inner_text()
    page.wait_for_timeout(100)  # the outline is drawn in the next animation frame
    rgb = page.evaluate(
        f"""() => {{
            const cv = document.querySelector('#grid-canvas');
            const x = Math.round(cv.width * {cell["col"]} / {COLS}) + 3;
            const y = Math.round(cv.height * ({cell["row"]} + 0.5) / {ROWS});
            return [...cv.getContext('2d').getImageData(x, y, 1, 1).data].slice(0, 3);
        }}"""
    )
    assert rgb[0] > 200 and 120 < rgb[1] < 190 and rgb[2] < 90, rgb


def test_retraining_policy_panel(page: Any, service: Service, shots: Path) -> None:
    pid = STATE["pid"]
    policy = api(page, service, "GET", f"/projects/{pid}/retraining-policy")
    page.goto(f"{service.url}/#/p/{pid}/models")
    page.wait_for_selector("#policy-form")
    assert page.input_value("#pol-mode") == policy["mode"] == "manual"
    assert page.input_value("#pol-cells") == str(policy["min_new_cells"])
    defaults = policy["defaults"]
    assert (
        f"default {defaults['min_new_cells']}" in page.locator("label[for=pol-cells]").inner_text()
    )
    assert "by hand" in page.locator("#next-training").inner_text()
    assert page.locator("#next-training li").count() == len(policy["next_training"]["kinds"])
    # Keyboard: the form is reachable in order.
    page.locator("#pol-mode").focus()
    page.keyboard.press("Tab")
    assert page.evaluate("document.activeElement.id") == "pol-images"
    wanted = policy["min_new_cells"] + 7
    page.fill("#pol-cells", str(wanted))
    page.fill("#pol-margin", "2.5")
    page.click("#pol-save")
    page.wait_for_selector("text=Retraining policy saved")
    after = api(page, service, "GET", f"/projects/{pid}/retraining-policy")
    assert after["min_new_cells"] == wanted and after["promote_margin_f1_points"] == 2.5
    assert after["mode"] == "manual" and after["updated_at"]
    page.reload()
    page.wait_for_selector("#policy-form")
    assert page.input_value("#pol-cells") == str(wanted)
    assert "Last changed" in page.locator("#pol-updated").inner_text()
    page.locator("#retraining-policy").scroll_into_view_if_needed()
    shot(page, shots, "17-retraining-policy")


def test_clip_pseudo_label_confusion(page: Any, service: Service, shots: Path) -> None:
    """The reviewed image of the flow was pseudo-labelled: its cells fill the matrix."""
    pid = STATE["pid"]
    data = api(page, service, "GET", f"/projects/{pid}/pseudo-label-confusion")
    assert data["cells_compared"] > 0, data
    page.goto(f"{service.url}/#/p/{pid}/models")
    page.wait_for_selector("#clip-confusion rect")
    n = len(data["classes"])
    assert page.locator("#clip-confusion rect").count() == n * n
    counts = page.locator("#clip-confusion text").evaluate_all("els => els.map(e => e.textContent)")
    assert "CLIP pseudo-label" in counts
    assert sum(int(t) for t in counts if t.isdigit()) == data["cells_compared"]
    assert page.locator("#edit-prompts").get_attribute("href") == f"#/p/{pid}/settings"
    page.locator("#clip-confusion-card").scroll_into_view_if_needed()
    shot(page, shots, "18-clip-confusion")


def test_held_out_scores_candidate_vs_active(page: Any, service: Service, shots: Path) -> None:
    """A retraining after the reviews is scored on the held-out reviewed images next to the
    active SeaFeats; the Models screen shows both sides (automatic promotion off here, so
    the rest of the flow keeps its active model)."""
    pid = STATE["pid"]
    api(
        page,
        service,
        "PUT",
        f"/projects/{pid}/retraining-policy",
        data=json.dumps({"auto_promote": False}),
        headers={"Content-Type": "application/json"},
    )
    job = api(
        page,
        service,
        "POST",
        f"/projects/{pid}/jobs",
        data=json.dumps(
            {
                "kind": "train_seafeats",
                "params": {"epochs": 1, "patch_size": 32, "init": "random"},
            }
        ),
        headers={"Content-Type": "application/json"},
    )
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:
        job = api(page, service, "GET", f"/projects/{pid}/jobs/{job['id']}")
        if job["state"] in ("succeeded", "failed", "cancelled"):
            break
        page.wait_for_timeout(300)
    assert job["state"] == "succeeded", job
    version_id = job["result"]["model_version_id"]
    while time.monotonic() < deadline:  # scored right after the training registers it
        version = api(page, service, "GET", f"/projects/{pid}/models/{version_id}")
        ev = (version["metrics"] or {}).get("held_out_eval") or {}
        if "decision" in ev:
            break
        page.wait_for_timeout(300)
    assert ev.get("candidate") and ev.get("active"), ev
    page.goto(f"{service.url}/#/p/{pid}/models")
    page.reload()  # the same URL as the step before: load the new version list
    page.click(f".version[data-version='{version_id}']")
    page.wait_for_selector("#held-out-table")
    head = [t.lower() for t in page.locator("#held-out-table thead th").all_inner_texts()]
    assert head[1] == f"this version #{version_id}", head
    assert head[2].startswith("active ") and head[2].endswith(
        f"#{ev['active']['model_version_id']}"
    ), head
    first = page.locator("#held-out-table tbody tr").first.locator("td").all_inner_texts()
    assert first[1] == f"{ev['candidate']['f1'] * 100:.1f}" and first[2] == (
        f"{ev['active']['f1'] * 100:.1f}"
    ), (first, ev)
    assert "kept as candidate" in page.locator("#held-out-eval").inner_text().lower()
    page.locator("#held-out-eval").scroll_into_view_if_needed()
    shot(page, shots, "19-held-out-scores")


def test_hostile_file_name_is_shown_as_text(page: Any, service: Service) -> None:
    pid = STATE["pid"]
    thumb = (Path(__file__).parent / "fixtures" / "thumb.jpg").read_bytes()
    name = '<img src=x onerror="window.__xss=1">.jpg'
    res = api(
        page,
        service,
        "POST",
        f"/projects/{pid}/images",
        multipart={"files": {"name": name, "mimeType": "image/jpeg", "buffer": thumb}},
    )
    assert res["files"][0]["status"] == "stored", res
    page.goto(f"{service.url}/#/p/{pid}/gallery")
    page.fill("#f-name", "onerror")
    page.wait_for_selector("#gallery-count:has-text('1 image')")
    assert "onerror" in page.locator(".tile:not([hidden]) .fname").inner_text()
    assert page.evaluate("window.__xss") is None
    assert page.locator(".tile img[src='x']").count() == 0
    page.fill("#f-name", "")
    page.wait_for_selector("#gallery-count:has-text('10 images')")


def test_gallery_stays_smooth_at_10000_images(page: Any, service: Service, shots: Path) -> None:
    """The list endpoint is answered with 10 000 synthetic rows (pages of 500) to check the
    virtual grid: only visible rows exist in the DOM and scroll frames stay cheap."""
    pid = STATE["pid"]
    thumb = (Path(__file__).parent / "fixtures" / "thumb.jpg").read_bytes()

    def images(route: Any) -> None:
        from urllib.parse import parse_qs, urlparse

        q = parse_qs(urlparse(route.request.url).query)
        start = int(q.get("cursor", ["0"])[0] or 0)
        limit = int(q.get("limit", ["100"])[0])
        stop = min(10_000, start + limit)
        items = [
            {
                "id": 100_000 + i,
                "project_id": pid,
                "sha256": "0" * 64,
                "original_filename": f"transect_{i // 500:02d}/DSC_{i:05d}.JPG",
                "width": 4624,
                "height": 2600,
                "size_bytes": 1,
                "mime": "image/jpeg",
                "site": f"Site {i % 7}",
                "latitude": None,
                "longitude": None,
                "depth": None,
                "taken_at": None,
                "uploaded_by": None,
                "created_at": "2024-06-01T00:00:00Z",
                "labels_version": 0,
                "label": (i % 5) if i % 5 < 4 else None,
                "label_name": None,
                "cells_reviewed": (i * 7) % 41,
                "review_state": "partly",
            }
            for i in range(start, stop)
        ]
        body = {"items": items, "next_cursor": str(stop) if stop < 10_000 else None}
        route.fulfill(status=200, content_type="application/json", body=json.dumps(body))

    def is_list(url: str) -> bool:
        return f"/api/v1/projects/{pid}/images?" in url

    def is_fake_thumb(url: str) -> bool:
        return "/api/v1/images/1000" in url or (
            "/api/v1/images/10" in url and url.endswith("/thumbnail")
        )

    def thumbs(route: Any) -> None:
        route.fulfill(status=200, content_type="image/jpeg", body=thumb)

    page.route(is_list, images)
    page.route(is_fake_thumb, thumbs)
    try:
        page.goto(f"{service.url}/#/p/{pid}/gallery")
        page.reload()  # the same URL as before: load it again, now through the routes
        page.wait_for_selector("#gallery-count:has-text('10000 images')", timeout=30_000)
        tiles = page.locator(".tile").count()
        result = page.evaluate(
            """async () => {
                const s = document.querySelector('#gallery-grid');
                const frames = [];
                let last = performance.now();
                for (let i = 0; i < 120; i++) {
                    s.scrollTop += 420;
                    await new Promise(requestAnimationFrame);
                    const now = performance.now();
                    frames.push(now - last);
                    last = now;
                }
                s.scrollTop = s.scrollHeight;
                await new Promise(requestAnimationFrame);
                await new Promise(requestAnimationFrame);
                const names = [...document.querySelectorAll('.tile:not([hidden]) .fname')]
                    .map(e => e.textContent).sort();
                return { frames, names: names.length, last: names.pop(),
                         tilesAtEnd: document.querySelectorAll('.tile').length,
                         paint: window.__seagrassPerf.galleryPaintMs.slice(-120) };
            }"""
        )
        frames = sorted(result["frames"])
        paint = sorted(result["paint"])
        print(
            f"\nGALLERY 10 000 images: {tiles} tiles in the DOM; scrolling 120 frames: "
            f"median {frames[len(frames) // 2]:.1f} ms, "
            f"p95 {frames[int(0.95 * (len(frames) - 1))]:.1f} ms, max {frames[-1]:.1f} ms between "
            f"frames; grid JS per frame median {paint[len(paint) // 2]:.2f} ms, "
            f"p95 {paint[int(0.95 * (len(paint) - 1))]:.2f} ms, max {paint[-1]:.2f} ms"
        )
        assert tiles < 200 and result["tilesAtEnd"] < 200
        assert result["last"] == "transect_19/DSC_09999.JPG"
        page.locator("#gallery-grid").focus()
        page.keyboard.press("End")
        assert page.locator(".tile.focused .fname").inner_text() == "transect_19/DSC_09999.JPG"
        shot(page, shots, "15-gallery-10000")
    finally:
        page.unroute(is_list)
        page.unroute(is_fake_thumb)


def focus_walk(page: Any, presses: int) -> list[str]:
    seen = []
    for _ in range(presses):
        page.keyboard.press("Tab")
        seen.append(
            page.evaluate(
                """() => { const e = document.activeElement;
                if (!e || e === document.body) return '(body)';
                const s = getComputedStyle(e);
                const visible = s.outlineStyle !== 'none' && parseFloat(s.outlineWidth) > 0;
                const d = e.dataset;
                return (e.id || d.nav || d.source || d.class || d.action
                        || e.getAttribute('aria-label') || e.textContent.trim().slice(0, 20))
                       + (visible ? '' : ' [NO FOCUS RING]'); }"""
            )
        )
    return seen


def test_keyboard_reachability(page: Any, service: Service) -> None:
    pid = STATE["pid"]
    page.goto(f"{service.url}/#/p/{pid}/review/{STATE['review_image']}")
    page.wait_for_selector("#grid-canvas[data-ready='1']")
    page.locator("body").focus()
    seen = focus_walk(page, 40)
    for wanted in [
        "gallery",
        "upload",
        "jobs",
        "models",
        "prev",
        "next",
        "grid-canvas",
        "seafeats",
        "1",
        "opacity",
        "threshold",
        "accept-above",
        "accept-all",
    ]:
        assert any(s == wanted or s.startswith(wanted + " ") for s in seen), (wanted, seen)
    assert not [s for s in seen if "[NO FOCUS RING]" in s], seen

    page.goto(f"{service.url}/#/p/{pid}/gallery")
    page.wait_for_selector(".tile")
    page.locator("body").focus()
    seen = focus_walk(page, 45)
    for wanted in ["f-tag", "f-review", "f-site", "f-sort", "gallery-grid", "select-all"]:
        assert any(s.startswith(wanted) or wanted in s for s in seen), (wanted, seen)
    assert not [s for s in seen if "[NO FOCUS RING]" in s], seen

    page.goto(f"{service.url}/#/p/{pid}/models")
    page.wait_for_selector(".version")
    page.locator("details.expert").evaluate("e => { e.open = true; }")  # the expert cards
    page.locator("body").focus()
    seen = focus_walk(page, 30)
    for wanted in ["train", "pseudo_label", "train_seafeats", "predict", "make-ensemble"]:
        assert any(wanted in s for s in seen), (wanted, seen)


def test_no_console_errors(console: Console) -> None:
    assert console.unexpected() == []
