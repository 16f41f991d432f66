"""Accounts in the browser: invite a person from the members screen, who opens the
one-time link, sets a password and signs in with it later; a spent link shows a page
with the way forward; a site admin makes a sign-in link and deactivates a user; the
invited person's pages run under the content security policy without a violation."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from tests.frontend.conftest import Console, sign_in
from tests.frontend.server import EMAIL, PASSWORD, Service
from tests.frontend.test_survey_loop import api, shot

pytestmark = pytest.mark.browser

INVITED = "diver@example.org"
NEW_PASSWORD = "kelp forest 2024"


def test_invite_set_password_andsign_in(
    browser: Any, page: Any, service: Service, shots: Path, console: Console
) -> None:
    sign_in(page, service, EMAIL, PASSWORD)
    project = api(page, service, "POST", "/projects", data={"name": "Heron Island"})
    page.goto(f"{service.url}/#/p/{project['id']}/settings")
    page.wait_for_selector("#m-email")
    page.fill("#m-email", INVITED)
    page.select_option("#m-role", "annotator")
    page.click("text=Invite new person")
    dialog = page.locator("dialog[open]")
    dialog.wait_for()
    link = dialog.locator("input").input_value()
    assert "/api/v1/auth/login-link?token=" in link
    shot(page, shots, "acc-01-invite-link")
    dialog.locator("button:has-text('OK')").click()
    page.wait_for_selector(f".member-row:has-text('{INVITED}')")
    shot(page, shots, "acc-02-members", full=True)

    # The invited person, in a browser of their own.
    context = browser.new_context(viewport={"width": 1280, "height": 800})
    other = context.new_page()
    errors: list[str] = []
    other.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    other.goto(link)
    other.wait_for_selector("#pw-new")
    assert "set-password" in other.url
    assert other.locator("text=Set a password now").count() == 1
    shot(other, shots, "acc-03-set-password")
    other.fill("#pw-new", NEW_PASSWORD)
    other.fill("#pw-again", NEW_PASSWORD)
    other.click("#pw-new >> xpath=ancestor::form//button[@type='submit']")
    other.wait_for_selector("text=Password saved")
    # The link is spent: opening it again shows a page that says what to do.
    spent = other.goto(link)
    assert spent is not None and spent.status == 410
    assert other.locator("text=already been used").count() == 1
    shot(other, shots, "acc-04-spent-link")
    # Signed out (cookies gone), the page's button leads to the sign-in form.
    context.clear_cookies()
    other.click("text=Go to sign in")
    other.wait_for_selector("#email")
    sign_in(other, service, INVITED, NEW_PASSWORD)
    # The policy is in force in this context: any violation is a console error. The spent
    # link's 410 is the one error the browser reports.
    assert [e for e in errors if "status of 410" not in e] == []
    context.close()


def test_admin_makes_link_and_deactivates(page: Any, service: Service, shots: Path) -> None:
    page.goto(f"{service.url}/#/account")
    page.wait_for_selector(f".member-row[data-user='{INVITED}']")
    row = page.locator(f".member-row[data-user='{INVITED}']")
    row.locator("text=Sign-in link").click()
    dialog = page.locator("dialog[open]")
    dialog.wait_for()
    assert "token=" in dialog.locator("input").input_value()
    dialog.locator("button:has-text('OK')").click()
    row.locator("button:has-text('Deactivate')").click()
    page.wait_for_selector(f".member-row[data-user='{INVITED}']:has-text('deactivated')")
    shot(page, shots, "acc-05-account-admin", full=True)
    users = {u["email"]: u for u in api(page, service, "GET", "/users")}
    assert users[INVITED]["is_active"] is False


def test_no_console_errors(console: Console) -> None:
    assert console.unexpected() == []
