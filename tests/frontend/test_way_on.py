"""Every step says what comes next, in the browser: a first password set through an
invitation's one-time link leads into the invited project (the set-password form and
its banner gone); Train in a project without tagged images is disabled with the reason
and the next step; Train opens one dialog however often it is pressed, then shows its
running chain with the chain's progress (its steps' progress) and opens that chain
instead of another dialog; job rows agree with themselves (a running step is running,
a finished job shows no stage). Pages run at desktop and phone sizes."""

from __future__ import annotations

import re
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from playwright.sync_api import expect

from tests.frontend.conftest import (
    SIZES,
    Console,
    running_service,
    sign_in,
    signed_in_desktop,
    watch_console,
)
from tests.frontend.server import EMAIL, PASSWORD, Service
from tests.frontend.test_survey_loop import api, shot
from tests.frontend.test_train_button import import_survey, tagged_folder_zip
from tests.frontend.test_uploads_reports import AXE_JS, axe_violations, require_axe

pytestmark = [pytest.mark.browser, pytest.mark.slow, pytest.mark.timeout(500)]

PHOTO = Path(__file__).parent / "fixtures" / "thumb.jpg"
FINISHED = ("succeeded", "failed", "cancelled")


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Service]:
    # Without CLIP weights Train runs SeaFeats and prediction: the shortest chain.
    with running_service(tmp_path_factory.mktemp("way-on"), tiny_clip=False) as svc:
        yield svc


def upload_photo(page: Any, service: Service, pid: int) -> None:
    photo = {"name": "untagged.jpg", "mimeType": "image/jpeg", "buffer": PHOTO.read_bytes()}
    api(page, service, "POST", f"/projects/{pid}/images", multipart={"files": photo})


@pytest.mark.parametrize("sized_page", SIZES, indirect=True, ids=["desktop", "phone"])
def test_a_first_password_leads_into_the_invited_project(
    sized_page: tuple[Any, Console], browser: Any, service: Service, shots: Path
) -> None:
    page, console = sized_page
    width, height = page.viewport_size["width"], page.viewport_size["height"]
    sign_in(page, service, EMAIL, PASSWORD)
    name = f"Jervis Bay {width}"
    pid = api(page, service, "POST", "/projects", data={"name": name})["id"]
    newcomer = f"newcomer{width}@example.org"
    made = api(
        page,
        service,
        "POST",
        f"/projects/{pid}/invites",
        data={"email": newcomer, "role": "annotator"},
    )
    link = made["login_link"]["url"]

    context = browser.new_context(viewport={"width": width, "height": height})
    other = context.new_page()
    other.set_default_timeout(20_000)
    theirs = Console()
    watch_console(other, theirs)
    try:
        other.goto(link)
        other.wait_for_selector("#pw-new")
        assert other.locator("text=You signed in with a one-time link").count() == 1
        shot(other, shots, f"way-01-set-password-{width}")
        other.fill("#pw-new", "eelgrass-meadow-7")
        other.fill("#pw-again", "eelgrass-meadow-7")
        other.locator("#pw-new >> xpath=ancestor::form//button[@type='submit']").click()
        # On into the project they were invited to, told what happened and what next.
        other.wait_for_url(f"**/#/p/{pid}/gallery")
        note = other.locator(".toast.ok:has-text('Password saved')")
        note.wait_for()
        text = note.inner_text()
        assert "from now on, sign in with your email and this password" in text
        assert f"This is {name}, the project you were invited to" in text
        assert other.locator("#pw-new").count() == 0
        assert other.locator("text=You signed in with a one-time link").count() == 0
        shot(other, shots, f"way-02-landed-in-project-{width}")
        assert not theirs.unexpected(), theirs.unexpected()
    finally:
        context.close()
    assert not console.unexpected(), console.unexpected()


@pytest.mark.parametrize("sized_page", SIZES, indirect=True, ids=["desktop", "phone"])
def test_train_without_tagged_images_says_why_and_what_next(
    sized_page: tuple[Any, Console], service: Service, shots: Path
) -> None:
    page, console = sized_page
    width = page.viewport_size["width"]
    sign_in(page, service, EMAIL, PASSWORD)
    pid = api(page, service, "POST", "/projects", data={"name": f"Untagged {width}"})["id"]
    page.goto(f"{service.url}/#/p/{pid}/jobs")
    why = page.locator("#train-blocked")
    why.wait_for()
    assert page.locator("#train").is_disabled()
    assert page.locator("#train").get_attribute("aria-describedby") == "train-blocked"
    assert "no photos at all" in why.inner_text() and "then press Train" in why.inner_text()
    assert why.locator(f"a[href='#/p/{pid}/upload']").inner_text() == "Go to Upload"
    why.scroll_into_view_if_needed()
    shot(page, shots, f"way-03-train-no-photos-{width}")

    upload_photo(page, service, pid)
    page.goto(f"{service.url}/#/p/{pid}/models")
    why = page.locator("#train-blocked")
    why.wait_for()
    assert page.locator("#train").is_disabled()
    assert "its one photo has no tag" in why.inner_text()
    assert "Tag photos in the gallery" in why.inner_text()
    assert why.locator(f"a[href='#/p/{pid}/gallery']").count() == 1
    why.scroll_into_view_if_needed()
    shot(page, shots, f"way-04-train-untagged-{width}")
    page.locator("#train").click(force=True)
    page.wait_for_timeout(300)
    assert page.locator("dialog[open]").count() == 0
    assert not console.unexpected(), console.unexpected()


def chain_and_step(page: Any, service: Service, pid: int) -> tuple[dict[str, Any], Any]:
    """The project's Train chain (waited for: Start Train's request may still be on its
    way) and its SeaFeats step's job (None before it exists)."""
    deadline = time.monotonic() + 30
    while True:
        items = api(page, service, "GET", f"/projects/{pid}/jobs", params={"limit": 20})["items"]
        chain = next((j for j in items if j["kind"] == "train"), None)
        if chain is not None:
            step = next((j for j in items if j["kind"] == "train_seafeats"), None)
            return chain, step
        assert time.monotonic() < deadline, "Start Train made no chain"
        page.wait_for_timeout(250)


def test_train_opens_once_then_shows_and_opens_its_running_chain(
    page: Any, console: Console, service: Service, shots: Path, tmp_path: Path
) -> None:
    # The module's page bypasses the content security policy, so axe can run in it.
    axe = AXE_JS.is_file()
    sign_in(page, service, EMAIL, PASSWORD)
    pid = api(
        page, service, "POST", "/projects", data={"name": "Chain", "grid_rows": 2, "grid_cols": 3}
    )["id"]
    # A training long enough to watch; the test cancels it once it has seen enough.
    slow = {"epochs": 1000, "patch_size": 32, "batch_size": 8}
    api(
        page,
        service,
        "PUT",
        f"/projects/{pid}/retraining-policy",
        data={"train_params": {"seafeats": slow}},
    )
    import_survey(page, service, pid, tagged_folder_zip(tmp_path, 6), 6)
    page.goto(f"{service.url}/#/p/{pid}/jobs")
    train = page.locator("#train")
    train.wait_for()
    assert train.is_enabled() and page.locator("#train-blocked").is_hidden()

    # A double press opens one dialog.
    train.dblclick()
    page.locator("dialog[open]").wait_for()
    page.wait_for_timeout(800)
    assert page.locator("dialog[open]").count() == 1
    shot(page, shots, "way-05-one-dialog-1440")
    if axe:
        assert axe_violations(page) == []
    page.locator("dialog[open]").get_by_role("button", name="Start Train").click()

    # The chain's progress is its step's progress: seen once SeaFeats is a few % in.
    deadline = time.monotonic() + 240
    chain, step = chain_and_step(page, service, pid)
    while time.monotonic() < deadline:
        chain, step = chain_and_step(page, service, pid)
        running = step is not None and step["state"] == "running"
        if running and step["progress"] >= 0.06 and chain["progress"] >= 0.02:
            break
        assert chain["state"] not in FINISHED, chain
        page.wait_for_timeout(500)
    else:
        raise AssertionError(f"the chain did not move with its step: {chain} {step}")
    assert step is not None
    steps = len([s for s in chain["result"]["plan"]["steps"] if s["run"]])
    # Half the chain's steps in a share each: it trails its step by one report at most.
    assert chain["progress"] <= step["progress"] / steps + 0.01
    row = page.locator(f"article.job[data-job-id='{chain['id']}']")
    expect(row.locator(".bar .num")).not_to_have_text("0%", timeout=20_000)
    expect(row.locator("li[data-step='seafeats']")).to_contain_text(
        re.compile(rf"running, \d+% \(job #{step['id']}\)")
    )
    assert "waiting" not in row.locator("li[data-step='seafeats']").inner_text()
    # The button shows the running chain with its progress, and opens it.
    expect(train).to_have_text(re.compile(r"Train running · \d+%"), timeout=10_000)
    page.evaluate("window.scrollTo(0, 0)")
    train.click()
    expect(row).to_be_focused()
    page.wait_for_timeout(300)
    assert page.locator("dialog[open]").count() == 0
    shot(page, shots, "way-06-running-chain-1440")
    if axe:
        assert axe_violations(page) == []
    # From another screen it opens the chain on the Jobs screen.
    page.goto(f"{service.url}/#/p/{pid}/models")
    expect(page.locator("#train")).to_have_text(re.compile(r"Train running"))
    page.set_viewport_size({"width": 390, "height": 844})
    shot(page, shots, "way-07-running-button-390")
    page.locator("#train").click()
    page.wait_for_url("**/jobs")
    expect(page.locator(f"article.job[data-job-id='{chain['id']}']")).to_be_focused()
    assert page.locator("dialog[open]").count() == 0
    shot(page, shots, "way-08-running-chain-390")
    page.set_viewport_size({"width": 1440, "height": 900})

    # Stopped: finished rows show no stage, and the button offers Train again.
    api(page, service, "POST", f"/projects/{pid}/jobs/{chain['id']}/cancel")
    api(page, service, "POST", f"/projects/{pid}/jobs/{step['id']}/cancel")
    for job_id in (chain["id"], step["id"]):
        done = page.locator(f"article.job[data-job-id='{job_id}']")
        expect(done.locator(".badge")).to_have_text(re.compile("failed|cancelled"), timeout=60_000)
        assert "Stage:" not in done.locator(".meta").inner_text()
    expect(page.locator("#train")).to_have_text("Train", timeout=10_000)
    assert not console.unexpected(), console.unexpected()


def test_blocked_train_has_no_serious_accessibility_violations(
    browser: Any, service: Service
) -> None:
    require_axe()
    with signed_in_desktop(browser, service) as page:
        pid = api(page, service, "POST", "/projects", data={"name": "Axe untagged"})["id"]
        page.goto(f"{service.url}/#/p/{pid}/jobs")
        page.locator("#train-blocked").wait_for()
        assert axe_violations(page) == []
