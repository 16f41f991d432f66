"""The API documentation page works with the machine offline and the content security
policy in force: Swagger UI's files come from the installation, not from a CDN."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from tests.frontend.conftest import Console, watch_console
from tests.frontend.server import Service
from tests.frontend.test_survey_loop import shot

pytestmark = pytest.mark.browser


@pytest.mark.parametrize(("width", "height"), [(1440, 900), (390, 844)])
def test_api_docs_render_offline_under_the_policy(
    browser: Any, service: Service, shots: Path, width: int, height: int
) -> None:
    context = browser.new_context(viewport={"width": width, "height": height})
    page = context.new_page()
    console = Console()
    watch_console(page, console)
    elsewhere: list[str] = []

    def only_this_server(route: Any) -> None:
        # Anything not served by the installation itself fails, as it would offline.
        if route.request.url.startswith(service.url):
            route.continue_()
        else:
            elsewhere.append(route.request.url)
            route.abort()

    page.route("**/*", only_this_server)
    try:
        page.goto(f"{service.url}/api/docs")
        page.wait_for_selector(".opblock", timeout=30_000)
        assert page.locator(".opblock-summary-path", has_text="/api/v1/predict").count() >= 1
        assert page.locator(".info .title").first.inner_text().startswith("Seagrass survey service")
        shot(page, shots, f"40-api-docs-{width}")
    finally:
        context.close()
    assert not elsewhere, f"the docs page reached outside the installation: {elsewhere}"
    assert not console.unexpected(), console.unexpected()
