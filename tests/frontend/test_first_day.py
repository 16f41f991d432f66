"""A first day without a guide, in the browser: the account screen's token card says what
the tokens are for, links the API documentation and, once a token is made, gives a ready
curl line for /predict with it; re-inviting a member says they already are one. Pages run
with the content security policy in force, at desktop and phone sizes."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from playwright.sync_api import expect

from tests.frontend.conftest import SIZES, Console, sign_in, signed_in_desktop
from tests.frontend.server import EMAIL, PASSWORD, Service
from tests.frontend.test_survey_loop import api, shot
from tests.frontend.test_uploads_reports import axe_violations, require_axe

pytestmark = [pytest.mark.browser, pytest.mark.slow, pytest.mark.timeout(300)]


@pytest.mark.parametrize("sized_page", SIZES, indirect=True, ids=["desktop", "phone"])
def test_token_card_says_api_links_docs_and_gives_a_curl_line(
    sized_page: tuple[Any, Console], service: Service, shots: Path
) -> None:
    page, console = sized_page
    width = page.viewport_size["width"]
    sign_in(page, service, EMAIL, PASSWORD)
    # The way in, from any screen: the user-name link says the tokens are behind it.
    assert "API tokens" in (page.locator("a.user").get_attribute("title") or "")
    page.goto(f"{service.url}/#/account")
    card = page.locator("section[aria-labelledby=sec-tokens]")
    card.wait_for()
    assert "API tokens for scripts and robots" in card.locator("h2").inner_text()
    docs = card.locator("a[href='/api/docs']")
    assert docs.count() == 1 and docs.is_visible()
    shot(page, shots, f"fd-01-token-card-{width}", full=True)

    page.fill("#tok-name", f"AUV camera {width}")
    card.locator("button[type=submit]").click()
    dialog = page.locator("dialog[open]")
    dialog.wait_for()
    token = dialog.locator("input[aria-label='Your new API token']").input_value()
    assert len(token) > 20
    curl = dialog.locator("input[aria-label='A curl line for predict']").input_value()
    assert curl.startswith("curl ")
    assert f"Authorization: Bearer {token}" in curl
    assert f"{service.url}/api/v1/predict" in curl
    assert "project_id=PROJECT_ID" in curl and "file=@" in curl
    assert dialog.locator("a[href='/api/docs']").count() == 1
    shot(page, shots, f"fd-02-token-curl-{width}")
    dialog.locator("button:has-text('OK')").click()
    assert not console.unexpected(), console.unexpected()


@pytest.mark.parametrize("sized_page", SIZES, indirect=True, ids=["desktop", "phone"])
def test_inviting_a_member_again_says_they_already_are(
    sized_page: tuple[Any, Console], service: Service, shots: Path
) -> None:
    page, console = sized_page
    width = page.viewport_size["width"]
    diver = f"diver{width}@example.org"
    sign_in(page, service, EMAIL, PASSWORD)
    project = api(page, service, "POST", "/projects", data={"name": f"Moreton Bay {width}"})
    page.goto(f"{service.url}/#/p/{project['id']}/settings")
    page.wait_for_selector("#m-email")
    page.fill("#m-email", diver)
    page.select_option("#m-role", "annotator")
    page.click("text=Invite new person")
    # The test service has no public URL: the dialog says the link opens only here.
    warning = page.locator("dialog[open] [data-link-warning]")
    warning.wait_for()
    assert "opens only on the server itself" in warning.inner_text()
    assert "SEAGRASS_PUBLIC_URL" in warning.inner_text()
    shot(page, shots, f"fd-05-invite-link-warning-{width}")
    page.locator("dialog[open] button:has-text('OK')").click()
    page.wait_for_selector(f".member-row:has-text('{diver}')")
    # The 409 is the answer the page expects; the browser logs it as a failed load.
    console.allowed.append("status of 409")
    for button in ("Invite new person", "Add member"):
        page.fill("#m-email", diver.upper())
        page.select_option("#m-role", "viewer")
        page.click(f"text={button}")
        note = page.locator("#already-member")
        note.wait_for()
        assert note.get_attribute("role") == "status"
        text = note.inner_text()
        assert f"{diver} is already a member of this project, as annotator" in text
        assert "change it in their row" in text
        assert page.locator("dialog[open]").count() == 0
        assert page.locator(".toast.bad").count() == 0
        # Focus moves to their role menu once the member list has redrawn.
        expect(page.get_by_label(f"Role of {diver}")).to_be_focused()
    note.scroll_into_view_if_needed()
    shot(page, shots, f"fd-03-already-member-{width}")
    # A real add hides the note again.
    page.fill("#m-email", f"skipper{width}@example.org")
    page.click("text=Add member")
    page.wait_for_selector(f".member-row:has-text('skipper{width}@example.org')")
    assert page.locator("#already-member").is_hidden()
    assert not console.unexpected(), console.unexpected()


@pytest.mark.parametrize("sized_page", SIZES, indirect=True, ids=["desktop", "phone"])
def test_an_empty_geojson_says_why_beside_its_link(
    sized_page: tuple[Any, Console], service: Service, shots: Path
) -> None:
    page, console = sized_page
    width = page.viewport_size["width"]
    sign_in(page, service, EMAIL, PASSWORD)
    project = api(page, service, "POST", "/projects", data={"name": f"Unmapped {width}"})
    page.goto(f"{service.url}/#/p/{project['id']}/cover")
    page.wait_for_selector("#map-empty")
    note = page.locator("#export-list li:has(a[data-export=geojson]) #geojson-empty")
    note.wait_for()
    assert "No image has a position yet, so the GeoJSON has no points" in note.inner_text()
    assert "latitude and longitude" in note.inner_text()
    # The link still downloads the (empty) collection.
    geo = api(page, service, "GET", f"/projects/{project['id']}/exports/geojson")
    assert geo["type"] == "FeatureCollection" and geo["features"] == []
    note.scroll_into_view_if_needed()
    shot(page, shots, f"fd-04-empty-geojson-{width}")
    assert not console.unexpected(), console.unexpected()


def test_account_and_members_have_no_serious_accessibility_violations(
    browser: Any, service: Service
) -> None:
    require_axe()
    with signed_in_desktop(browser, service) as page:
        page.goto(f"{service.url}/#/account")
        page.wait_for_selector("a[href='/api/docs']")
        assert axe_violations(page) == []
        page.fill("#tok-name", "axe check")
        page.locator("section[aria-labelledby=sec-tokens] button[type=submit]").click()
        page.locator("dialog[open]").wait_for()
        assert axe_violations(page) == []
        page.locator("dialog[open] button:has-text('OK')").click()
        project = api(page, service, "POST", "/projects", data={"name": "Axe Bay"})
        members = f"/projects/{project['id']}/members"
        api(page, service, "POST", members, data={"email": "axe@example.org"})
        page.goto(f"{service.url}/#/p/{project['id']}/settings")
        page.fill("#m-email", "axe@example.org")
        page.click("button:has-text('Add member')")
        page.locator("#already-member").wait_for()
        assert axe_violations(page) == []
        page.goto(f"{service.url}/#/p/{project['id']}/cover")
        page.locator("#geojson-empty").wait_for()
        assert axe_violations(page) == []
