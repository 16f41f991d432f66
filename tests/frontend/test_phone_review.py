"""Review on a phone and the first day's rough edges, in a real browser against a real
service: at 390x844 with a touch screen the paint classes sit right by the grid (a bar
that stays in view), a rectangle is filled by touch through a "Fill rectangle" mode, the
keyboard help is hidden on touch devices and the gallery's thumbnails start near the
top; leaving Review says what was saved and offers an Undo that restores the cells;
toasts stack in one place that covers no control, capped and dismissable; the U key
says why it does nothing when Unclassified cells are off; the fill button, the members
card and the header fit a phone's width. Screenshots at 1440x900 and 390x844.
"""

from __future__ import annotations

import io
import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.conftest import SAMPLE_PHOTO
from tests.frontend.conftest import Console, running_service, watch_console
from tests.frontend.server import EMAIL, PASSWORD, Service
from tests.frontend.test_survey_loop import api
from tests.frontend.test_uploads_reports import axe_violations, require_axe

pytestmark = [pytest.mark.browser, pytest.mark.slow, pytest.mark.timeout(300)]

ROWS, COLS = 4, 6
DESKTOP = {"width": 1440, "height": 900}
PHONE = {"width": 390, "height": 844}
SHOTS = Path(os.environ.get("SEAGRASS_PHONE_SHOTS", "/tmp/shots/phone"))
STATE: dict[str, Any] = {}
LONG_EMAIL = "marine.field.technician@moreton-bay-survey.example.org"


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Service]:
    with running_service(tmp_path_factory.mktemp("phone-review"), tiny_clip=False) as svc:
        yield svc


@pytest.fixture(scope="module")
def shots() -> Path:
    SHOTS.mkdir(parents=True, exist_ok=True)
    return SHOTS


def new_page(browser: Any, viewport: dict[str, int], *, touch: bool = False) -> tuple[Any, Any]:
    ctx = browser.new_context(
        viewport=viewport, device_scale_factor=1, bypass_csp=True,
        has_touch=touch, is_mobile=touch,
    )  # fmt: skip
    page = ctx.new_page()
    page.set_default_timeout(20_000)
    return ctx, page


def sign_in(page: Any, service: Service) -> None:
    page.goto(f"{service.url}/")
    page.wait_for_selector("#email")
    page.fill("#email", EMAIL)
    page.fill("#password", PASSWORD)
    page.click("form button[type=submit]")
    page.wait_for_selector("text=New project")


def shot(page: Any, shots: Path, name: str, *, full: bool = False) -> None:
    page.wait_for_timeout(250)
    page.screenshot(path=str(shots / f"{name}.png"), full_page=full)


def put_json(page: Any, service: Service, path: str, body: Any, method: str = "PUT") -> Any:
    return api(
        page, service, method, path,
        data=json.dumps(body), headers={"Content-Type": "application/json"},
    )  # fmt: skip


def photo(seed: int) -> bytes:
    """The shared underwater frame with one pixel changed: a different file each time."""
    from PIL import Image

    with Image.open(SAMPLE_PHOTO) as frame:
        img = frame.convert("RGB")
    img.putpixel((seed, seed), (seed * 40 % 256, 0, 0))
    out = io.BytesIO()
    img.save(out, format="JPEG", quality=90)
    return out.getvalue()


def upload(page: Any, service: Service, pid: int, name: str, seed: int) -> int:
    out = api(
        page, service, "POST", f"/projects/{pid}/images",
        multipart={"files": {"name": name, "mimeType": "image/jpeg", "buffer": photo(seed)}},
    )  # fmt: skip
    (image_id,) = [f["image_id"] for f in out["files"] if f["status"] == "stored"]
    return int(image_id)


def open_review(page: Any, service: Service, pid: int, image_id: int) -> None:
    page.goto(f"{service.url}/#/p/{pid}/review/{image_id}")
    page.wait_for_selector(f"#grid-canvas[data-ready='1'][data-image='{image_id}']")
    page.wait_for_timeout(300)  # the fit and the queue's line settle


def box(page: Any, selector: str) -> dict[str, float]:
    b = page.locator(selector).first.bounding_box()
    assert b is not None, f"{selector} is not on screen"
    return dict(b)


def cell_centre(page: Any, row: int, col: int) -> tuple[float, float]:
    b = box(page, "#grid-canvas")
    return b["x"] + (col + 0.5) * b["width"] / COLS, b["y"] + (row + 0.5) * b["height"] / ROWS


def cells(page: Any, service: Service, image_id: int) -> dict[tuple[int, int], int]:
    state = api(page, service, "GET", f"/images/{image_id}/cells")
    return {(c["row"], c["col"]): c["label"] for c in state["cells"]}


def overflowing(page: Any) -> list[str]:
    """Elements whose right edge passes the viewport's (the page scrolls sideways)."""
    return list(
        page.evaluate(
            """() => { const w = document.documentElement.clientWidth;
            return [...document.querySelectorAll('body *')]
              .filter(e => { const r = e.getBoundingClientRect();
                             return r.width > 0 && r.right > w + 1; })
              .slice(0, 8).map(e => `${e.tagName}.${e.className?.baseVal ?? e.className}`
                + ` "${(e.textContent || '').trim().slice(0, 30)}" ${Math.round(e.getBoundingClientRect().right)}px`); }"""
        )
    )


def test_setup(browser: Any, service: Service) -> None:
    ctx, page = new_page(browser, DESKTOP)
    sign_in(page, service)
    body = {"name": "Moreton Bay phone", "grid_rows": ROWS, "grid_cols": COLS}
    pid = api(page, service, "POST", "/projects", data=body)["id"]
    first = upload(page, service, pid, "IMG_0012.jpg", 1)
    second = upload(page, service, pid, "IMG_0013.jpg", 2)
    third = upload(page, service, pid, "IMG_0014.jpg", 3)
    # A second member, so the members card has a Remove button for someone else.
    members = f"/projects/{pid}/members"
    api(page, service, "POST", members, data={"email": LONG_EMAIL, "role": "annotator"})
    STATE.update(pid=pid, first=first, second=second, third=third)
    ctx.close()
