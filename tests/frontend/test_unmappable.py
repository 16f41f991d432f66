"""Photos no model can map, in the browser: an upload of a 1x1 photo, a 1x10000 one, a
truncated file and a real photo says which were stored, which refused, and why the two
tiny ones cannot be mapped; the gallery's note lists them with why and their tiles say
so; the review screen of one says why; the cover report leaves them out of its counts,
which agree. Desktop (1440x900) and phone (390x844), axe clean."""

from __future__ import annotations

import io
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from PIL import Image as PILImage

from tests.frontend.conftest import SIZES, Console, sign_in, sized_context_page
from tests.frontend.server import EMAIL, PASSWORD, Service
from tests.frontend.test_survey_loop import api, shot
from tests.frontend.test_uploads_reports import assert_fits, axe_violations, require_axe

pytestmark = [pytest.mark.browser, pytest.mark.timeout(300)]


def _png(width: int, height: int) -> bytes:
    out = io.BytesIO()
    PILImage.new("RGB", (width, height), (30, 110, 70)).save(out, format="PNG")
    return out.getvalue()


def _photos(folder: Path) -> list[str]:
    folder.mkdir(parents=True, exist_ok=True)
    whole = io.BytesIO()
    PILImage.new("RGB", (192, 128), (40, 120, 80)).save(whole, format="JPEG", quality=90)
    files = {
        "speck.png": _png(1, 1),
        "sliver.png": _png(1, 10000),
        "meadow.jpg": whole.getvalue(),
        "truncated.jpg": whole.getvalue()[:400],
    }
    for name, data in files.items():
        (folder / name).write_bytes(data)
    return [str(folder / name) for name in files]


@pytest.fixture
def sized_page(browser: Any, request: pytest.FixtureRequest) -> Iterator[tuple[Any, Console]]:
    # Without the policy, so that axe can be injected.
    options = {"device_scale_factor": 1, "bypass_csp": True}
    with sized_context_page(browser, request.param, **options) as opened:
        yield opened


@pytest.mark.parametrize("sized_page", SIZES, indirect=True, ids=["desktop", "phone"])
def test_photos_that_cannot_be_mapped_say_why_everywhere(
    sized_page: tuple[Any, Console], service: Service, shots: Path, tmp_path: Path
) -> None:
    require_axe()
    page, console = sized_page
    width = page.viewport_size["width"]
    out = shots  # SEAGRASS_SCREENSHOTS picks the folder
    sign_in(page, service, EMAIL, PASSWORD)
    project = api(
        page, service, "POST", "/projects",
        data={"name": f"Tiny photos {width}", "grid_rows": 5, "grid_cols": 8},
    )  # fmt: skip
    pid = project["id"]

    # Upload: two stored but too small, one refused, one stored and mappable.
    page.goto(f"{service.url}/#/p/{pid}/upload")
    page.wait_for_selector("#file-input", state="attached")
    page.set_input_files("#file-input", _photos(tmp_path / "photos"))
    page.click("#start-upload")
    page.wait_for_selector("#to-gallery:not([hidden])")
    speck = page.locator(".upload-item[data-file='speck.png']")
    assert "unmappable" in (speck.get_attribute("class") or "")
    assert "Too small to map: 1x1 px" in speck.locator(".why").inner_text()
    sliver = page.locator(".upload-item[data-file='sliver.png'] .why").inner_text()
    assert "Too small to map: 1x10000 px" in sliver
    assert page.locator(".upload-item.rejected[data-file='truncated.jpg']").count() == 1
    meadow = page.locator(".upload-item.stored[data-file='meadow.jpg']")
    assert "unmappable" not in (meadow.get_attribute("class") or "")
    summary = page.inner_text("#upload-summary")
    assert "3 stored" in summary and "2 cannot be mapped" in summary, summary
    shot(page, out, f"unmappable-01-upload-{width}", full=True)
    assert axe_violations(page) == []

    # Gallery: the note lists both with why; their tiles say they cannot be mapped.
    page.goto(f"{service.url}/#/p/{pid}/gallery")
    note = page.locator("#unmappable-note")
    note.wait_for()
    assert note.locator("summary").inner_text() == "2 photos cannot be mapped: see why"
    note.locator("summary").click()
    items = note.locator("li")
    assert items.count() == 2
    listed = " ".join(items.all_inner_texts())
    assert "speck.png" in listed and "1x1 px" in listed and "1x10000 px" in listed
    tiles = page.locator(".tile .conf:has-text('cannot map')")
    assert tiles.count() == 2
    shot(page, out, f"unmappable-02-gallery-{width}", full=True)
    assert axe_violations(page) == []
    if width < 600:
        assert_fits(page)

    # The review screen of the 1x1 photo says why, before any prediction is awaited.
    note.locator("a:has-text('speck.png')").click()
    reason = page.locator("#unmappable-reason")
    reason.wait_for()
    assert reason.inner_text().startswith("Too small to map: 1x1 px")
    shot(page, out, f"unmappable-03-review-{width}")

    # Cover report: the tiny photos are left out, and the counts agree.
    page.goto(f"{service.url}/#/p/{pid}/cover")
    page.locator("#cover-unmappable").wait_for()
    cells = page.inner_text("#cell-counts")
    assert "in 1 image " in cells, cells
    assert "2 photos cannot be mapped: see why" in page.inner_text("#cover-unmappable")
    shot(page, out, f"unmappable-04-cover-{width}", full=True)
    assert axe_violations(page) == []
    assert not console.unexpected(), console.unexpected()
