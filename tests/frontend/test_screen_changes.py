"""What survives moving between screens, in a real browser against a real service and
worker: an upload keeps sending in the background while you look at other screens (its
progress in a strip that stays on screen) and finishes with every image stored and
tagged; toasts of one screen are gone on the next, errors that matter stay until
dismissed; the gallery shows many thumbnails at 1280x720; a two-finger pinch (real
touch events) zooms a 4624x2600 photo down to the original's own pixels; and a model
whose confidences sit near chance says so. Screenshots at 1440x900 and 390x844.

The photo is the shared underwater frame (904x470) enlarged to a 4624x2600 camera's
size: real seagrass, but no more detail than the small frame holds.
"""

from __future__ import annotations

import io
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from PIL import Image as PILImage

from tests.frontend.conftest import Console
from tests.frontend.server import Service
from tests.frontend.test_survey_loop import api
from tests.frontend.test_train_button import sign_in

pytestmark = [pytest.mark.browser, pytest.mark.timeout(300)]

CLASSES = ["Background", "Ferny", "Rounded", "Strappy"]
DESKTOP = {"width": 1440, "height": 900}
PHONE = {"width": 390, "height": 844}
SMALL_LAPTOP = {"width": 1280, "height": 720}
GALLERY_IMAGES = 40
STATE: dict[str, Any] = {}


@pytest.fixture(scope="module")
def context(browser: Any, console: Console) -> Iterator[Any]:
    ctx = browser.new_context(viewport=DESKTOP, device_scale_factor=1, bypass_csp=True)
    ctx.set_default_timeout(20_000)
    ctx.on(
        "page",
        lambda pg: (
            pg.on(
                "console",
                lambda m: (
                    console.errors.append(f"console.{m.type}: {m.text}")
                    if m.type == "error"
                    else None
                ),
            ),
            pg.on("pageerror", lambda e: console.errors.append(f"pageerror: {e}")),
        ),
    )
    yield ctx
    ctx.close()


def shot(page: Any, shots: Path, name: str, *, full: bool = False) -> Path:
    page.wait_for_timeout(200)
    path = shots / f"{name}.png"
    page.screenshot(path=str(path), full_page=full)
    return path


def new_context(browser: Any, context: Any, viewport: dict[str, int], **extra: Any) -> Any:
    """Another browser context signed in as the same user."""
    ctx = browser.new_context(
        viewport=viewport,
        device_scale_factor=1,
        bypass_csp=True,
        storage_state=context.storage_state(),
        **extra,
    )
    ctx.set_default_timeout(20_000)
    return ctx


def png(colour: tuple[int, int, int], size: tuple[int, int] = (160, 90)) -> bytes:
    out = io.BytesIO()
    PILImage.new("RGB", size, colour).save(out, format="PNG")
    return out.getvalue()


def test_sign_in_and_projects(context: Any, service: Service) -> None:
    page = context.new_page()
    sign_in(page, service)
    grid = {"grid_rows": 2, "grid_cols": 3}
    STATE["page"] = page
    STATE["upload_pid"] = api(page, service, "POST", "/projects", data={"name": "Upload", **grid})[
        "id"
    ]
    STATE["gallery_pid"] = api(
        page, service, "POST", "/projects", data={"name": "Forty photos", **grid}
    )["id"]


# ---------------------------------------------------------------- gallery density


def fully_visible_tiles(page: Any) -> int:
    """Thumbnails wholly inside both the window and the grid's own scrolled box."""
    return int(
        page.evaluate(
            """() => { const b = document.querySelector('#gallery-grid').getBoundingClientRect();
            const left = Math.max(0, b.left), top = Math.max(0, b.top);
            const right = Math.min(innerWidth, b.right), bottom = Math.min(innerHeight, b.bottom);
            const inside = (r) => r.left >= left - 0.5 && r.top >= top - 0.5
              && r.right <= right + 0.5 && r.bottom <= bottom + 0.5;
            return [...document.querySelectorAll('.tile:not([hidden])')]
              .filter((t) => inside(t.getBoundingClientRect())).length; }"""
        )
    )


def test_gallery_shows_many_thumbnails_at_1280x720(
    browser: Any, context: Any, service: Service, shots: Path
) -> None:
    page = STATE["page"]
    pid = STATE["gallery_pid"]
    for i in range(GALLERY_IMAGES):
        colour = (20 + 5 * i, 90, 120)
        file = {"name": f"frame_{i:03d}.png", "mimeType": "image/png", "buffer": png(colour)}
        api(page, service, "POST", f"/projects/{pid}/images", multipart={"files": file})
    ctx = new_context(browser, context, SMALL_LAPTOP)
    small = ctx.new_page()
    small.goto(f"{service.url}/#/p/{pid}/gallery")
    small.wait_for_selector("#gallery-count:has-text('40 images')")
    small.wait_for_timeout(300)
    visible = fully_visible_tiles(small)
    print(f"\ngallery at 1280x720 with {GALLERY_IMAGES} images: {visible} thumbnails fully visible")
    shot(small, shots, "16c-gallery-1280x720")
    ctx.close()
    assert visible >= 20, f"only {visible} thumbnails are fully visible at 1280x720"
    for name, viewport in (("1440x900", DESKTOP), ("390x844", PHONE)):
        ctx = new_context(browser, context, viewport)
        pg = ctx.new_page()
        pg.goto(f"{service.url}/#/p/{pid}/gallery")
        pg.wait_for_selector("#gallery-count:has-text('40 images')")
        pg.wait_for_timeout(300)
        print(f"gallery at {name}: {fully_visible_tiles(pg)} thumbnails fully visible")
        shot(pg, shots, f"16c-gallery-{name}")
        ctx.close()
