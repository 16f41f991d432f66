"""Account limits in the browser: a project admin who may not create projects or
invite new people is told why and who can allow it; a sign-in link opened in a
browser already signed in asks before switching accounts, and both answers work
(under the content security policy, in a context of its own)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from tests.frontend.conftest import Console, sign_in
from tests.frontend.server import EMAIL, PASSWORD, Service
from tests.frontend.test_survey_loop import api, shot

pytestmark = pytest.mark.browser

LEAD = "lead@example.org"
LEAD_PASSWORD = "posidonia meadow 7"
DIVER = "diver2@example.org"


def _me(page: Any, service: Service) -> str:
    return str(page.request.get(f"{service.url}/api/v1/auth/me").json()["email"])


def test_limits_are_explained_and_a_link_asks_before_switching(
    browser: Any, page: Any, service: Service, shots: Path, console: Console
) -> None:
    sign_in(page, service, EMAIL, PASSWORD)
    project = api(page, service, "POST", "/projects", data={"name": "Moreton Bay"})
    api(page, service, "POST", "/users", data={"email": LEAD, "password": LEAD_PASSWORD})
    api(
        page,
        service,
        "POST",
        f"/projects/{project['id']}/members",
        data={"email": LEAD, "role": "admin"},
    )
    diver = api(page, service, "POST", "/users", data={"email": DIVER})
    link = api(page, service, "POST", f"/users/{diver['id']}/login-link", data={})["url"]

    # The project lead, in a browser of their own with the policy in force.
    context = browser.new_context(viewport={"width": 1280, "height": 800})
    lead = context.new_page()
    errors: list[str] = []
    lead.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    sign_in(lead, service, LEAD, LEAD_PASSWORD)
    refused = lead.locator("#create-refused")
    refused.wait_for()
    assert "site administrator" in refused.inner_text()
    assert lead.locator("a:has-text('New project')").count() == 0
    shot(lead, shots, "lim-01-projects-cannot-create")
    lead.goto(f"{service.url}/#/projects/new")
    lead.wait_for_selector("#create-refused")
    lead.goto(f"{service.url}/#/p/{project['id']}/settings")
    lead.wait_for_selector("#invite-refused")
    assert lead.locator("text=Invite new person").count() == 0
    assert "SEAGRASS_PROJECT_ADMINS_MAY_INVITE" in lead.locator("#invite-refused").inner_text()
    lead.locator("#invite-refused").scroll_into_view_if_needed()
    shot(lead, shots, "lim-02-members-cannot-invite")

    # Someone sends the lead a sign-in link of another account: it asks first.
    lead.goto(link)
    lead.wait_for_selector("#switch-account")
    text = lead.locator("main").inner_text()
    assert LEAD in text and DIVER in text
    shot(lead, shots, "lim-03-switch-account")
    lead.click("#stay-signed-in")
    lead.wait_for_selector("h1:has-text('Projects')")
    assert _me(lead, service) == LEAD
    # Opened again (it was not spent), and this time switched.
    lead.goto(link)
    lead.click("#switch-account")
    lead.wait_for_selector("#pw-new")
    assert "set-password" in lead.url
    assert _me(lead, service) == DIVER
    shot(lead, shots, "lim-04-switched")
    assert errors == []
    context.close()

    # The site admin still sees the user list, with the allow-projects switch.
    page.goto(f"{service.url}/#/account")
    row = page.locator(f".member-row[data-user='{LEAD}']")
    row.locator("button:has-text('Allow projects')").click()
    row.locator("button:has-text('Stop projects')").wait_for()
    users = {u["email"]: u for u in api(page, service, "GET", "/users")}
    assert users[LEAD]["may_create_projects"] is True
    # The diver never set a password: the list says so, beside their sign-in link.
    assert page.locator(f".member-row[data-user='{DIVER}'] >> text=no password yet").count() == 1
    assert page.locator(f".member-row[data-user='{LEAD}'] >> text=no password yet").count() == 0
    shot(page, shots, "lim-05-allow-projects", full=True)


def test_no_console_errors(console: Console) -> None:
    assert console.unexpected() == []
