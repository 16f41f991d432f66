"""Sites and surveys in a real browser: the gallery's metadata editor sets survey and
transect and the cover report groups by them; the Sites and surveys screen lists sites
and surveys, saves many survey names and dates at once (a refused row is marked and
nothing is saved), renames a site, places the images with no site, and edits the cover
settings with plain-word checks. axe finds no serious violation; screenshots at 1440
and 390 px, and nothing scrolls sideways on the phone."""

from __future__ import annotations

import contextlib
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.frontend.server import Service
from tests.frontend.test_survey_cover import _photo, _seed, desktop_page
from tests.frontend.test_survey_loop import api
from tests.frontend.test_uploads_reports import (
    PHONE,
    assert_fits,
    axe_violations,
    require_axe,
)

pytestmark = [pytest.mark.browser, pytest.mark.timeout(300)]


@contextlib.contextmanager
def _phone(browser: Any, ctx: Any) -> Iterator[Any]:
    """A phone-sized page signed in as ``ctx`` is."""
    phone = browser.new_context(viewport=PHONE, device_scale_factor=1, bypass_csp=True,
                                storage_state=ctx.storage_state(), is_mobile=True,
                                has_touch=True)  # fmt: skip
    try:
        yield phone.new_page()
    finally:
        phone.close()


def _edit_metadata(page: Any, images: int, fields: dict[str, str]) -> None:
    """Fill the open metadata editor of ``images`` images and save."""
    dialog = page.locator("dialog[open]")
    assert f"Metadata of {images} images" in dialog.inner_text()
    for name, value in fields.items():
        page.fill(f"#meta-{name}", value)
    dialog.get_by_role("button", name="Save").click()


def _bar_labels(page: Any) -> list[str]:
    return page.eval_on_selector_all(
        "#cover-by-box svg title", "els => els.map(e => e.textContent)"
    )


def test_gallery_sets_survey_and_transect_and_the_report_groups_by_them(
    browser: Any, service: Service, shots: Path
) -> None:
    ctx, page = desktop_page(browser, service)
    pid = _seed(page, service)
    page.goto(f"{service.url}/#/p/{pid}/gallery")
    page.wait_for_selector(".tile")
    page.select_option("#f-sort", "filename")
    page.wait_for_selector(".tile[data-index='0']:has-text('Ch-2026-03-14-0')")
    page.locator(".tile[data-index='0']").click()
    page.keyboard.press("Shift+ArrowRight")
    page.click("#edit-metadata")
    _edit_metadata(page, 2, {"survey": "Night dive", "transect": "T9"})
    page.wait_for_selector(".toast:has-text('Saved the metadata of 2 images')")
    page.wait_for_selector("dialog[open]", state="detached")
    page.goto(f"{service.url}/#/p/{pid}/cover")
    page.wait_for_selector("#cover-by-box svg")
    assert "Channel" in _bar_labels(page)
    page.select_option("#cover-by", "survey")
    page.wait_for_function(
        "() => [...document.querySelectorAll('#cover-by-box svg title')]"
        ".some(t => t.textContent === 'Night dive')"
    )
    assert {"2026-03-14", "2026-09-02", "Night dive"} <= set(_bar_labels(page))
    page.select_option("#cover-by", "transect")
    page.wait_for_function(
        "() => [...document.querySelectorAll('#cover-by-box svg title')]"
        ".some(t => t.textContent === 'Channel · Night dive · T9')"
    )
    assert "North bank · 2026-03-14 · T1" in _bar_labels(page)
    page.screenshot(path=str(shots / "cover-by-transect-1440.png"), full_page=True)
    with _phone(browser, ctx) as small:
        small.goto(f"{service.url}/#/p/{pid}/cover")
        small.wait_for_selector("#cover-by-box svg")
        small.select_option("#cover-by", "survey")
        small.wait_for_selector("#cover-by-box svg title:text-is('Night dive')", state="attached")
        small.wait_for_timeout(300)
        assert_fits(small)
        small.locator("#cover-by-box").scroll_into_view_if_needed()
        small.screenshot(path=str(shots / "cover-by-survey-390.png"))
    ctx.close()


def _open_screen(page: Any, service: Service, pid: int) -> None:
    page.goto(f"{service.url}/#/p/{pid}/surveys")
    page.wait_for_selector("#survey-list")


def test_sites_and_surveys_screen(browser: Any, service: Service, shots: Path) -> None:
    ctx, page = desktop_page(browser, service)
    pid = _seed(page, service)
    for n in range(2):  # two photos nobody placed yet
        photo = {"name": f"loose-{n}.png", "mimeType": "image/png", "buffer": _photo(90 + n)}
        api(page, service, "POST", f"/projects/{pid}/images", multipart={"files": photo})
    _open_screen(page, service, pid)
    assert page.inner_text("#unplaced-site") == "2 images of 18 have no site"
    assert page.inner_text("#unplaced-survey") == "2 images of 18 have no survey"
    rows = page.locator("#survey-list tbody tr")
    assert rows.count() == 2 and "8" in rows.first.inner_text()
    # A name another survey keeps is refused on its row, and nothing is saved.
    first, second = rows.nth(0), rows.nth(1)
    first.locator("input[type=date]").fill("2026-03-15")
    second.locator("input[type=text]").fill("2026-03-14")
    page.click("#surveys-save")
    page.wait_for_selector("#surveys-status.bad")
    assert "Nothing was saved" in page.inner_text("#surveys-status")
    assert "already named '2026-03-14'" in second.locator(".row-problem").inner_text()
    listed = api(page, service, "GET", f"/projects/{pid}/surveys")
    assert [s["date"] for s in listed] == ["2026-03-14", "2026-09-02"]
    second.locator("input[type=text]").fill("Spring visit")
    page.click("#surveys-save")
    page.wait_for_selector("#surveys-status.ok")
    status = page.inner_text("#surveys-status")
    assert "Saved 2 surveys" in status and "“2026-09-02” is now “Spring visit”" in status, status
    assert "is dated 2026-03-15" in status
    # Rename a site.
    page.click("#site-list button[aria-label='Rename site Channel']")
    page.fill("#site-new-name", "Main channel")
    page.locator("dialog[open]").get_by_role("button", name="Rename").click()
    page.wait_for_selector("#sites-status.ok")
    assert "Renamed the site “Channel” to “Main channel” on 8 images" in page.inner_text(
        "#sites-status"
    )
    assert page.locator("#site-list tr[data-site='Main channel']").count() == 1
    # The images with no site: listed, then placed with the metadata editor.
    page.click("[data-show=site]")
    page.wait_for_selector(".unplaced-list li a:has-text('loose-0.png')")
    page.click("[data-set=site]")
    _edit_metadata(page, 2, {"site": "South spit", "survey": "Spring visit"})
    page.wait_for_selector("#unplaced-status.ok")
    page.wait_for_selector("#all-placed")
    assert page.locator("#site-list tr[data-site='South spit']").count() == 1
    # Cover settings: a group without a name is refused in words; then saved.
    page.check("#cover-classes")
    page.click("#group-add")
    page.click("#cover-settings-save")
    page.wait_for_selector("#cover-settings-status.bad")
    assert "Group 1 needs a name" in page.inner_text("#cover-settings-status")
    page.fill("#group-name-0", "Ferny")
    page.click("#cover-settings-save")
    assert "a class's name" in page.inner_text("#cover-settings-status")
    page.fill("#group-name-0", "Strap-leaved")
    page.click("#cover-settings-save")
    assert "has no classes" in page.inner_text("#cover-settings-status")
    page.check("#group-0-class-2")
    page.check("#group-0-class-3")
    page.click("#cover-settings-save")
    page.wait_for_selector("#cover-settings-status.ok")
    status = page.inner_text("#cover-settings-status")
    assert "now gives each figure's cover class" in status, status
    assert "adds the group “Strap-leaved” (Rounded + Strappy)" in status, status
    project = api(page, service, "GET", f"/projects/{pid}")
    assert project["cover_classes"] is True
    assert project["class_groups"] == {"Strap-leaved": ["Rounded", "Strappy"]}
    # A scale of the project's own: edges that break a rule are refused in words (the
    # rules ui-config serves), good ones are saved and said, and the report uses them.
    assert page.is_checked("#cover-scale-default")
    page.fill("#cover-edges", "0, 10, 30, 70")
    assert page.is_checked("#cover-scale-own")
    page.click("#cover-settings-save")
    page.wait_for_selector("#cover-settings-status.bad")
    assert "The last edge must be 100 %, not 70" in page.inner_text("#cover-settings-status")
    page.fill("#cover-edges", "0, 10, 10, 100")
    page.click("#cover-settings-save")
    assert "The edge 10 comes twice" in page.inner_text("#cover-settings-status")
    page.fill("#cover-edges", "0, 10, 30, 70, 100")
    page.click("#cover-settings-save")
    page.wait_for_selector("#cover-settings-status.ok")
    status = page.inner_text("#cover-settings-status")
    own = "the project's own scale (0-10, 10-30, 30-70, 70-100 %)"
    assert f"cover classes are now on {own}" in status, status
    assert api(page, service, "GET", f"/projects/{pid}")["cover_class_bounds"] == [
        0,
        10,
        30,
        70,
        100,
    ]
    page.evaluate("window.scrollTo(0, 0)")
    page.screenshot(path=str(shots / "sites-surveys-1440.png"), full_page=True)
    require_axe()
    found = axe_violations(page)
    assert not found, found
    with _phone(browser, ctx) as small:
        _open_screen(small, service, pid)
        small.wait_for_selector("#group-name-0")
        small.wait_for_timeout(300)
        assert_fits(small)
        small.screenshot(path=str(shots / "sites-surveys-390.png"), full_page=True)
        assert not axe_violations(small)
        assert small.input_value("#cover-edges") == "0, 10, 30, 70, 100"
        small.goto(f"{service.url}/#/p/{pid}/cover")
        small.wait_for_selector("#cover-scale-used")
        small.locator("#cover-scale-used").scroll_into_view_if_needed()
        assert_fits(small)
        small.screenshot(path=str(shots / "cover-scale-390.png"))
    page.goto(f"{service.url}/#/p/{pid}/cover")
    page.wait_for_selector("#cover-scale-used")
    assert own in page.inner_text("#cover-scale-used")
    shown = page.locator("#cover-scale-used").locator("xpath=..").inner_text()
    assert re.search(r"\[(0-10|10-30|30-70|70-100) %\]", shown), shown
    page.locator("#cover-scale-used").scroll_into_view_if_needed()
    page.screenshot(path=str(shots / "cover-scale-1440.png"))
    ctx.close()


def test_an_empty_project_and_a_viewer_are_told_what_to_do(
    browser: Any, service: Service, shots: Path
) -> None:
    ctx, page = desktop_page(browser, service)
    pid = api(page, service, "POST", "/projects", data={"name": "Empty bay"})["id"]
    page.goto(f"{service.url}/#/p/{pid}/surveys")
    page.wait_for_selector("#surveys-empty")
    assert "No surveys yet" in page.inner_text("#surveys-empty")
    assert "No image has a site yet" in page.inner_text("#sites-empty")
    assert "Upload a survey folder first" in page.inner_text("#unplaced-card")
    assert "No groups of your own yet" in page.inner_text("#groups-empty")
    page.click("#cover-settings-save")
    assert "Nothing to save" in page.inner_text("#cover-settings-status")
    page.click("#surveys-by-date")
    page.wait_for_selector("#surveys-status:has-text('nothing moved')")

    # A viewer (the project as the server would answer a viewer) sees, and may not change.
    def as_viewer(route: Any) -> None:
        response = route.fetch()
        route.fulfill(response=response, json={**response.json(), "role": "viewer"})

    page.route(f"**/api/v1/projects/{pid}", as_viewer)
    page.reload()
    page.wait_for_selector("#surveys-readonly")
    assert "annotators and admins" in page.inner_text("#surveys-readonly")
    assert "Only a project admin" in page.inner_text("#cover-settings-readonly")
    assert page.locator("#cover-classes").is_disabled()
    assert page.locator("#surveys-save, #cover-settings-save, #group-add").count() == 0
    page.screenshot(path=str(shots / "sites-surveys-viewer-1440.png"), full_page=True)
    ctx.close()
