"""Fixtures of the browser suite: a real service (API + worker) on a temporary SQLite
database, and Debian's chromium driven by Playwright's sync API."""

from __future__ import annotations

import contextlib
import functools
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from tests.frontend.server import EMAIL, PASSWORD, Service, make_service, seed_database
from tests.support.tiny_clip import TinyClip, build_tiny_clip

CHROMIUM = Path(os.environ.get("SEAGRASS_CHROMIUM", "/usr/bin/chromium"))
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-quic",
]
REPO_ROOT = Path(__file__).resolve().parents[2]
SCREENSHOTS = Path(os.environ.get("SEAGRASS_SCREENSHOTS", REPO_ROOT / "artifacts" / "screenshots"))


def require_chromium() -> None:
    if CHROMIUM.is_file() and os.access(CHROMIUM, os.X_OK):
        return
    message = (
        f"!!! chromium is not installed at {CHROMIUM}; run `apt-get install -y chromium` "
        "(or `bash tests/ensure_chromium.sh`). The browser tests are NOT being run. !!!"
    )
    if os.environ.get("CI") == "true":
        pytest.fail(message)
    pytest.skip(message)


@dataclass
class Console:
    """Console errors and uncaught exceptions of every page, with the expected ones
    (HTTP statuses a test provokes on purpose) filtered out by the test itself."""

    errors: list[str] = field(default_factory=list)
    allowed: list[str] = field(default_factory=list)

    def unexpected(self) -> list[str]:
        return [e for e in self.errors if not any(a in e for a in self.allowed)]


@functools.cache
def _shared_parts(base: Path) -> tuple[Path, TinyClip]:
    """The seeded database and the tiny CLIP, built once per test session (``base`` is
    the session's temporary folder) and copied or read by every service."""
    parts = base / "service-parts"
    return seed_database(parts / "seed"), build_tiny_clip(parts / "clip")


@contextlib.contextmanager
def running_service(
    root: Path, *, tiny_clip: bool = True, env: dict[str, str] | None = None
) -> Iterator[Service]:
    """A started service (API and worker) under ``root``, with ``env`` added to its
    environment, stopped afterwards."""
    require_chromium()
    # Folders from tmp_path_factory.mktemp share the session's temporary folder.
    seed, clip = _shared_parts(root.parent)
    svc = make_service(root, tiny_clip=tiny_clip, clip=clip, seed=seed)
    svc.env.update(env or {})
    try:
        svc.start(worker=True)
        yield svc
    finally:
        # The service is thrown away: a short grace, not a patient warm shutdown.
        svc.stop(grace_s=3.0)


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Service]:
    with running_service(tmp_path_factory.mktemp("ui-service")) as svc:
        yield svc


@pytest.fixture(scope="module")
def browser(service: Service) -> Iterator[Any]:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        yield b
        b.close()


@pytest.fixture(scope="module")
def console() -> Console:
    require_chromium()
    return Console()


@pytest.fixture(scope="module")
def page(browser: Any, console: Console) -> Iterator[Any]:
    # Playwright's wait_for_function evaluates its predicate from a string, which the
    # service's content security policy forbids; tests/frontend/test_accounts.py drives
    # a context of its own with the policy in force.
    context = browser.new_context(
        viewport={"width": 1440, "height": 900}, device_scale_factor=1, bypass_csp=True
    )
    pg = context.new_page()
    pg.set_default_timeout(20_000)
    watch_console(pg, console)
    yield pg
    context.close()


def watch_console(pg: Any, console: Console) -> None:
    """Record the page's console errors and uncaught exceptions in ``console``."""
    pg.on(
        "console",
        lambda m: (
            console.errors.append(f"console.{m.type}: {m.text} @ {m.location.get('url', '')}")
            if m.type == "error"
            else None
        ),
    )
    pg.on("pageerror", lambda e: console.errors.append(f"pageerror: {e}"))


# The two widths every screen is checked at: a laptop and a phone.
SIZES = [(1440, 900), (390, 844)]


@contextlib.contextmanager
def sized_context_page(
    browser: Any, size: tuple[int, int], **options: Any
) -> Iterator[tuple[Any, Console]]:
    """A page in a context of its own at ``size`` (options go to ``new_context``), with
    its console errors recorded."""
    width, height = size
    context = browser.new_context(viewport={"width": width, "height": height}, **options)
    page = context.new_page()
    page.set_default_timeout(20_000)
    console = Console()
    watch_console(page, console)
    try:
        yield page, console
    finally:
        context.close()


@pytest.fixture
def sized_page(browser: Any, request: pytest.FixtureRequest) -> Iterator[tuple[Any, Console]]:
    """A page of its own context at the size the test names (indirect parameter), the
    content security policy in force."""
    with sized_context_page(browser, request.param) as opened:
        yield opened


@pytest.fixture(scope="module")
def shots() -> Path:
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    return SCREENSHOTS


def sign_in(page: Any, service: Service, email: str = EMAIL, password: str = PASSWORD) -> None:
    """Sign in (as the tests' admin unless told) through the login form and wait for the
    projects screen."""
    page.goto(f"{service.url}/#/login")
    page.wait_for_selector("#email")
    page.fill("#email", email)
    page.fill("#password", password)
    page.click("form button[type=submit]")
    page.wait_for_selector("h1:has-text('Projects')")


@contextlib.contextmanager
def signed_in_desktop(browser: Any, service: Service) -> Iterator[Any]:
    """The tests' admin signed in on a desktop-sized page of its own context (the policy
    bypassed, as on the module's page), closed afterwards."""
    with sized_context_page(browser, SIZES[0], bypass_csp=True) as (page, _console):
        sign_in(page, service, EMAIL, PASSWORD)
        yield page
