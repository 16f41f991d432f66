"""A first day without a guide, in the browser, on a server without CLIP weights: Train's
plan says what each step gives and why one is skipped in plain words (the technical
detail folded away), and says once that CLIP is missing, who can add it and (folded) how;
every next-step prompt follows from where the project stands (a tagged folder leads to
Train, no review before a model, a finished Train links the review, photos uploaded
untagged after a model do not send the step bar back to tagging). Desktop and phone."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.frontend.conftest import SIZES, Console, running_service, sign_in, signed_in_desktop
from tests.frontend.server import EMAIL, PASSWORD, Service
from tests.frontend.test_survey_loop import api, shot
from tests.frontend.test_train_button import (
    COLS,
    ROWS,
    import_survey,
    tagged_folder_zip,
    tiny_project,
    wait_chain,
)
from tests.frontend.test_uploads_reports import axe_violations, require_axe

pytestmark = [pytest.mark.browser, pytest.mark.slow, pytest.mark.timeout(600)]

# What a field ecologist cannot act on, which must not be in plain view.
JARGON = ("SimCLR pays", "random init", "seafeats init", "efficientnet_lite0's ImageNet weights")
WHO = "The person who runs the server can add"


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Service]:
    with running_service(tmp_path_factory.mktemp("next-steps"), tiny_clip=False) as svc:
        yield svc


def visible_text(page: Any) -> str:
    """What the screen shows (closed disclosures' contents are not rendered)."""
    return str(page.locator("main").inner_text())


@pytest.mark.parametrize("sized_page", SIZES, indirect=True, ids=["desktop", "phone"])
def test_plan_says_once_what_is_skipped_and_who_can_fix_it(
    sized_page: tuple[Any, Console], service: Service, shots: Path, tmp_path: Path
) -> None:
    page, console = sized_page
    width = page.viewport_size["width"]
    sign_in(page, service, EMAIL, PASSWORD)
    pid = tiny_project(page, service, f"Plan words {width}")
    import_survey(page, service, pid, tagged_folder_zip(tmp_path, 4), 4)
    page.goto(f"{service.url}/#/p/{pid}/jobs")
    notice = page.locator("#plan-notice")
    notice.wait_for()
    page.locator("#job-list").wait_for()
    text = visible_text(page)
    assert "SeaCLIP will be skipped: this server has no CLIP weights" in page.inner_text(
        "#train-plan"
    )
    # Said once on the screen, with who can fix it; the commands stay folded.
    assert text.count(WHO) == 1 and WHO in notice.inner_text()
    assert "weights import" not in text and "weights fetch" not in text
    for jargon in JARGON:
        assert jargon not in text, jargon
    # The experts' cards point at the notice instead of repeating it.
    page.click("details.expert > summary")
    page.locator("button[data-action=train_seaclip]").wait_for()
    assert page.locator("button[data-action=train_seaclip]").is_disabled()
    assert visible_text(page).count(WHO) == 1
    assert visible_text(page).count("weights import") == 0
    page.click("details.expert > summary")
    # How, for the person who runs the server: online, and offline where the file comes from.
    notice.locator("summary").click()
    how = page.locator("#plan-notice-how")
    how.wait_for()
    how_text = how.inner_text()
    assert "seagrass weights fetch --kind clip" in how_text
    assert "without internet" in how_text and "ViT-B-32.pt" in how_text
    assert "https://openaipublic.azureedge.net/" in how_text
    assert "seagrass weights import --kind clip ViT-B-32.pt" in how_text
    # The long address wraps: nothing scrolls sideways on a phone.
    assert page.evaluate("document.documentElement.scrollWidth") <= width
    notice.scroll_into_view_if_needed()
    shot(page, shots, f"ns-01-plan-notice-{width}", full=True)

    # The Train dialog: what each step gives, why SimCLR is skipped, detail folded.
    page.click("#train")
    dialog = page.locator("dialog[open]")
    dialog.wait_for()
    simclr = dialog.locator("li[data-step='simclr']")
    assert "skipped, not needed" in simclr.inner_text()
    assert "already learned from millions of photos" in simclr.inner_text()
    for jargon in JARGON:
        assert jargon not in dialog.inner_text(), jargon
    assert "learns to map each patch" in dialog.locator("li[data-step='seafeats']").inner_text()
    assert "no CLIP weights" in dialog.locator("li[data-step='seaclip']").inner_text()
    assert WHO not in dialog.inner_text()
    simclr.locator("summary").click()
    assert "efficientnet_lite0's ImageNet weights" in simclr.inner_text()
    assert "docs/job-kinds.md" in simclr.inner_text()
    shot(page, shots, f"ns-02-train-dialog-{width}")
    dialog.get_by_role("button", name="Cancel").click()

    # The Models screen says it once too, and its CLIP card offers no dead end (editing
    # prompts and running pseudo-labels again cannot work without the weights).
    page.goto(f"{service.url}/#/p/{pid}/models")
    note = page.locator("#clip-note")
    note.wait_for()
    assert "this server has no CLIP weights" in note.inner_text()
    assert page.locator("#edit-prompts").count() == 0
    assert visible_text(page).count(WHO) == 1
    note.scroll_into_view_if_needed()
    shot(page, shots, f"ns-07-models-clip-card-{width}")
    assert not console.unexpected(), console.unexpected()


def folder_of_classes(root: Path, images: int) -> Path:
    """A folder with one sub-folder per class of synthetic photos (nothing else in it)."""
    from ml.synthetic import make_survey

    survey = make_survey(
        root / "src", images=images, seed=8, rows=ROWS, cols=COLS, cell_size=(32, 32)
    )
    folder = root / "survey"
    for path in sorted(survey.root.rglob("*.png")):
        target = folder / path.relative_to(survey.root)
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(path.read_bytes())
    return folder


def phone_shot(page: Any, browser: Any, url: str, ready: str, shots: Path, name: str) -> None:
    phone = browser.new_context(
        viewport={"width": 390, "height": 844},
        device_scale_factor=1,
        bypass_csp=True,
        storage_state=page.context.storage_state(),
    )
    try:
        pg = phone.new_page()
        pg.goto(url)
        pg.wait_for_selector(ready)
        assert pg.evaluate("document.documentElement.scrollWidth") <= 390
        shot(pg, shots, name, full=True)
    finally:
        phone.close()


def current_step(page: Any) -> str:
    return str(page.locator("ol.steps li[aria-current=step]").inner_text())


def test_each_prompt_follows_where_the_project_stands(
    page: Any, browser: Any, service: Service, shots: Path, console: Console, tmp_path: Path
) -> None:
    sign_in(page, service, EMAIL, PASSWORD)
    pid = tiny_project(page, service, "Next steps")
    images = 4
    # Before anything: the gallery's bar says upload, and nothing offers a review.
    page.goto(f"{service.url}/#/p/{pid}/gallery")
    page.wait_for_selector("ol.steps li[aria-current=step]")
    assert "Upload photos" in current_step(page)
    assert page.locator("#open-queue").is_hidden()

    # A folder with one sub-folder per class: every photo arrives tagged, so the link
    # after the upload leads to Train, not to tagging.
    page.goto(f"{service.url}/#/p/{pid}/upload")
    page.wait_for_selector("#dropzone")
    page.set_input_files("#dir-input", str(folder_of_classes(tmp_path, images)))
    assert page.is_checked("#folder-tags")
    page.click("#start-upload")
    link = page.locator("#to-gallery:not([hidden])")
    link.wait_for(timeout=30_000)
    page.wait_for_selector("#upload-next:not([hidden])")
    assert link.inner_text() == "Train a model →"
    assert link.get_attribute("href") == f"#/p/{pid}/models"
    assert f"All {images} photos are tagged: press Train" in page.inner_text("#upload-next")
    assert "Tag them" not in visible_text(page)
    shot(page, shots, "ns-03-upload-finished-1440", full=True)
    phone_shot(
        page,
        browser,
        f"{service.url}/#/p/{pid}/upload",
        "#dropzone",
        shots,
        "ns-03-upload-screen-390",
    )

    # The gallery: Train is next, its button leads there, and still no review before a model.
    page.goto(f"{service.url}/#/p/{pid}/gallery")
    page.wait_for_selector("#next-step:not([hidden])")
    assert "Press Train" in current_step(page)
    assert page.inner_text("#next-step") == "Train a model"
    assert page.locator("#open-queue").is_hidden()
    assert "press Train" in page.inner_text("#gallery-next")
    shot(page, shots, "ns-04-gallery-before-train-1440")
    phone_shot(
        page, browser, f"{service.url}/#/p/{pid}/gallery", "#next-step:not([hidden])", shots,
        "ns-04-gallery-before-train-390",
    )  # fmt: skip

    # After Train: the finished chain links the review of the patch maps.
    started = api(page, service, "POST", f"/projects/{pid}/train", data={})
    page.goto(f"{service.url}/#/p/{pid}/jobs")
    chain = wait_chain(page, service, pid)
    assert chain["state"] == "succeeded", chain
    assert started["job"]["id"] == chain["id"]
    after = page.locator(f"#next-after-{chain['id']}")
    after.wait_for(timeout=30_000)
    review = after.locator("a")
    assert review.inner_text() == "Review patch maps →"
    assert review.get_attribute("href") == f"#/p/{pid}/review"
    after.scroll_into_view_if_needed()
    shot(page, shots, "ns-05-train-done-1440")
    phone_shot(
        page, browser, f"{service.url}/#/p/{pid}/jobs", f"#next-after-{chain['id']}:not([hidden])",
        shots, "ns-05-train-done-390",
    )  # fmt: skip

    # The gallery now leads to the review.
    page.goto(f"{service.url}/#/p/{pid}/gallery")
    page.wait_for_selector("#open-queue.primary:not([hidden])")
    assert "Review patch maps" in current_step(page)
    assert page.locator("#next-step").is_hidden()

    # An untagged photo uploaded after the model: it waits for its patch map (or, once
    # predicted, review is next again); the bar never goes back to tagging.
    from ml.synthetic import make_survey

    extra = make_survey(
        tmp_path / "extra", images=1, seed=21, rows=ROWS, cols=COLS, cell_size=(32, 32)
    )
    photo = next(extra.root.rglob("*.png")).read_bytes()
    uploaded = api(
        page,
        service,
        "POST",
        f"/projects/{pid}/images",
        multipart={"files": {"name": "new.png", "mimeType": "image/png", "buffer": photo}},
    )
    assert [f["status"] for f in uploaded["files"]] == ["stored"], uploaded
    progress = api(page, service, "GET", f"/projects/{pid}/progress")
    assert (progress["images"], progress["tagged"], progress["models"]) == (images + 1, images, 1)
    page.reload()  # the same address: a fresh gallery
    page.wait_for_selector(f"#gallery-count:has-text('{images + 1} images')")
    page.wait_for_selector("ol.steps li[aria-current=step]")
    bar = page.locator("ol.steps li")
    assert "done" in (bar.nth(1).get_attribute("class") or ""), "tagging stays done"
    assert "Tag" not in current_step(page)
    assert any(
        step in current_step(page) for step in ("Every photo predicted", "Review patch maps")
    )
    assert "untagged" in page.inner_text("#gallery-grid")
    page.evaluate("window.scrollTo(0, 0)")
    shot(page, shots, "ns-06-gallery-after-untagged-upload-1440")
    assert not console.unexpected(), console.unexpected()


def test_prompts_have_no_serious_accessibility_violations(
    browser: Any, service: Service, tmp_path: Path
) -> None:
    require_axe()
    with signed_in_desktop(browser, service) as page:
        pid = tiny_project(page, service, "Axe next steps")
        import_survey(page, service, pid, tagged_folder_zip(tmp_path, 3), 3)
        page.goto(f"{service.url}/#/p/{pid}/jobs")
        page.locator("#plan-notice summary").click()
        page.locator("#plan-notice-how").wait_for()
        assert axe_violations(page) == []
        page.goto(f"{service.url}/#/p/{pid}/gallery")
        page.wait_for_selector("#next-step:not([hidden])")
        assert axe_violations(page) == []
