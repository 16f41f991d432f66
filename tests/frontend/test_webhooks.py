"""Webhooks in project settings, in the browser, against a real service whose worker
delivers to real local HTTP servers: a bad address is refused with the reason, a new
hook's secret is shown once with a copy button, a test delivery shows in the log, a
failing hook is paused and says why, and it can be resumed and deleted."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from playwright.sync_api import expect

from tests.frontend.conftest import Console, running_service, sign_in
from tests.frontend.server import EMAIL, PASSWORD, Service
from tests.frontend.test_survey_loop import api, shot
from tests.frontend.test_uploads_reports import axe_violations, require_axe
from tests.support.receiver import Receiver, running_receiver

pytestmark = [pytest.mark.browser, pytest.mark.slow, pytest.mark.timeout(300)]


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Service]:
    """The suite's service, with one attempt per delivery and a pause after one failure,
    so the paused state shows within the test."""
    env = {
        "SEAGRASS_WEBHOOK_MAX_ATTEMPTS": "1",
        "SEAGRASS_WEBHOOK_PAUSE_AFTER_FAILURES": "1",
        "SEAGRASS_WEBHOOK_TIMEOUT_S": "2",
    }
    with running_service(tmp_path_factory.mktemp("ui-webhooks"), env=env) as svc:
        yield svc


@pytest.fixture(scope="module")
def receiver() -> Iterator[Receiver]:
    with running_receiver() as server:
        yield server


def _hook_row(page: Any, url: str) -> Any:
    return page.locator(f"article.webhook:has(.webhook-url:text-is('{url}'))")


def _reload_until(page: Any, url: str, text: str, timeout_s: float = 120.0) -> Any:
    """Reload settings until the hook's row shows ``text`` (the worker delivers meanwhile;
    generous, since the service does not wait for its worker, which imports torch)."""
    deadline = time.monotonic() + timeout_s
    while True:
        page.reload()
        page.wait_for_selector("#webhook-list")
        row = _hook_row(page, url)
        row.wait_for()
        if text in row.text_content():
            return row
        assert time.monotonic() < deadline, row.text_content()
        page.wait_for_timeout(1000)


def _add(page: Any, url: str, keep: tuple[str, ...] | None = None) -> str:
    """Add a hook through the form; returns the secret the dialog showed."""
    page.fill("#wh-url", url)
    if keep is not None:
        for box in page.locator("#webhook-add input[type=checkbox]").all():
            box.set_checked(box.get_attribute("value") in keep)
    page.click("#webhook-add button[type=submit]")
    dialog = page.locator("dialog[open]")
    dialog.wait_for()
    secret = str(dialog.locator("input").input_value())
    assert secret.startswith("whsec_")
    assert "shown only this once" in dialog.inner_text()
    assert dialog.locator("button:has-text('Copy')").count() == 1
    return secret


def test_webhooks_in_project_settings(
    page: Any, service: Service, shots: Path, console: Console, receiver: Receiver
) -> None:
    sign_in(page, service, EMAIL, PASSWORD)
    project = api(page, service, "POST", "/projects", data={"name": "Moreton Bay"})
    page.goto(f"{service.url}/#/p/{project['id']}/settings")
    page.wait_for_selector("#webhooks >> text=No webhooks yet")

    # A bad address: refused, with what to change, and nothing added.
    console.allowed.append("status of 422")
    page.fill("#wh-url", "ftp://files.example.org/in")
    page.click("#webhook-add button[type=submit]")
    error = page.locator("#webhook-add .error-box")
    error.wait_for()
    assert "only http:// and https://" in error.inner_text()
    assert page.locator("article.webhook").count() == 0
    page.locator("#webhooks").scroll_into_view_if_needed()
    shot(page, shots, "wh-01-bad-url")

    good = receiver.url("/ok")
    secret = _add(page, good, keep=("training.finished", "export.ready"))
    shot(page, shots, "wh-02-secret-once")
    page.locator("dialog[open] button:has-text('OK')").click()
    row = _hook_row(page, good)
    row.wait_for()
    assert "Training finished, Export ready" in row.text_content()
    assert "secret" not in str(api(page, service, "GET", f"/projects/{project['id']}/webhooks"))

    row.locator("button:has-text('Send test')").click()
    page.wait_for_selector("text=Test delivery queued")
    row = _reload_until(page, good, "succeeded")
    [got] = receiver.wait_for("/ok", timeout_s=5)
    assert got.signed_with(secret) and got.headers["x-seagrass-event"] == "ping"
    assert "answered HTTP 200" in row.text_content()

    # A receiver that fails: with one attempt and a pause after one failure, it pauses.
    failing = receiver.url("/fail")
    _add(page, failing)
    page.locator("dialog[open] button:has-text('OK')").click()
    _hook_row(page, failing).locator("button:has-text('Send test')").click()
    row = _reload_until(page, failing, "Paused: nothing is sent")
    assert "answered HTTP 500" in row.text_content()
    assert row.locator("button:has-text('Resume')").count() == 1
    row.scroll_into_view_if_needed()
    shot(page, shots, "wh-03-paused-and-log", full=True)

    row.locator("button:has-text('Resume')").click()
    page.wait_for_selector("text=Webhook resumed")
    row = _hook_row(page, failing)
    # The list is drawn again after the toast: wait for the row to lose its pause.
    expect(row).not_to_contain_text("Paused", timeout=10_000)
    assert row.locator("text=Send test").count() == 1

    _hook_row(page, good).locator("button:has-text('Delete')").click()
    page.locator("dialog[open] button:has-text('Delete')").click()
    page.wait_for_selector("text=Webhook deleted")
    _hook_row(page, good).wait_for(state="detached")  # the list redraws after the toast
    assert _hook_row(page, good).count() == 0 and _hook_row(page, failing).count() == 1
    shot(page, shots, "wh-04-after-delete")
    assert console.unexpected() == []
    require_axe()
    assert axe_violations(page) == []
