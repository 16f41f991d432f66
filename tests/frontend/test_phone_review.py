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
from tests.frontend.conftest import Console, running_service, sign_in, watch_console
from tests.frontend.server import Service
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
                + ` "${(e.textContent || '').trim().slice(0, 30)}"`
                + ` ${Math.round(e.getBoundingClientRect().right)}px`); }"""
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


def touch_drag(page: Any, start: tuple[float, float], stop: tuple[float, float]) -> None:
    """One finger from `start` to `stop`, as a touch screen sends it."""
    cdp = page.context.new_cdp_session(page)
    (x0, y0), (x1, y1) = start, stop
    cdp.send(
        "Input.dispatchTouchEvent", {"type": "touchStart", "touchPoints": [{"x": x0, "y": y0}]}
    )
    for k in range(1, 9):
        x, y = x0 + (x1 - x0) * k / 8, y0 + (y1 - y0) * k / 8
        cdp.send(
            "Input.dispatchTouchEvent", {"type": "touchMove", "touchPoints": [{"x": x, "y": y}]}
        )
    cdp.send("Input.dispatchTouchEvent", {"type": "touchEnd", "touchPoints": []})
    cdp.detach()
    # A finger's next tap comes a moment later; one at once is taken as the end of the
    # same gesture and clicks nothing.
    page.wait_for_timeout(500)


def save(page: Any, *, tap: bool = False) -> None:
    """Save the edits on screen (tap Save, or Ctrl+S) and wait until they are stored."""
    page.locator("#save-state.dirty").wait_for()
    if tap:
        page.locator("#save").tap()
    else:
        page.keyboard.press("Control+s")
    page.locator("#save-state.saved").wait_for()


def covered_by_toasts(page: Any) -> list[str]:
    """Controls a message lies over: points of each control that are the control's own
    with the messages out of the way (not clipped, not under a bar) but a message's
    with them shown."""
    return list(
        page.evaluate(
            """() => { const box = document.getElementById('toasts');
            const W = innerWidth, H = innerHeight, seen = [];
            const controls = [...document.querySelectorAll(
                'button, a[href], input, select, textarea, canvas, [role=radio]')]
              .filter(el => !el.closest('#toasts'));
            box.style.visibility = 'hidden';
            for (const el of controls) {
              const r = el.getBoundingClientRect();
              for (const [fx, fy] of [[.5, .5], [.1, .1], [.9, .1], [.1, .9], [.9, .9]]) {
                const x = r.left + r.width * fx, y = r.top + r.height * fy;
                if (x < 0 || y < 0 || x >= W || y >= H) continue;
                const top = document.elementFromPoint(x, y);
                if (top && (top === el || el.contains(top))) seen.push([el, x, y]);
              } }
            box.style.visibility = '';
            const out = new Set();
            for (const [el, x, y] of seen) {
              const top = document.elementFromPoint(x, y);
              if (top && top.closest('#toasts'))
                out.add(`${el.tagName}#${el.id} "${(el.textContent || '').trim().slice(0, 24)}"`);
            }
            return [...out]; }"""
        )
    )


def test_phone_review_keeps_the_classes_by_the_grid_and_fills_a_rectangle_by_touch(
    browser: Any, service: Service, shots: Path
) -> None:
    require_axe()
    pid, image_id = STATE["pid"], STATE["first"]
    ctx, page = new_page(browser, PHONE, touch=True)
    console = Console()
    watch_console(page, console)
    try:
        sign_in(page, service)
        open_review(page, service, pid, image_id)
        stage, picker = box(page, "#stage"), box(page, "#paint-card .class-picker")
        # The photo and every paint class are in view together, without scrolling.
        assert stage["y"] >= 0 and stage["y"] + stage["height"] <= PHONE["height"], stage
        assert picker["y"] >= stage["y"] + stage["height"], (picker, stage)
        assert picker["y"] + picker["height"] <= PHONE["height"], picker
        # Touch screens get no keyboard help.
        assert page.evaluate("matchMedia('(hover: none)').matches")
        assert page.locator(".shortcuts").is_hidden()
        assert page.locator("#save kbd").is_hidden()
        assert page.locator(".stage-hint .hint-touch").is_visible()
        shot(page, shots, "review-phone")
        # Scrolled down to the other tools, the classes are still in view.
        page.evaluate("window.scrollTo(0, document.documentElement.scrollHeight)")
        page.wait_for_timeout(200)
        picker = box(page, "#paint-card .class-picker")
        assert picker["y"] >= 0 and picker["y"] + picker["height"] <= PHONE["height"], picker
        shot(page, shots, "review-phone-scrolled")
        page.evaluate("window.scrollTo(0, 0)")
        page.wait_for_timeout(200)

        # One finger fills a rectangle once "Fill rectangle" is on: no Shift needed.
        page.locator("#paint-mode [data-mode=rect]").tap()
        assert page.locator("#paint-mode [data-mode=rect]").get_attribute("aria-checked") == "true"
        page.locator(".class-btn[data-class='1']").tap()
        touch_drag(page, cell_centre(page, 0, 0), cell_centre(page, 1, 2))
        page.locator(".toast:has-text('Filled 6 cells with Ferny')").wait_for()
        save(page, tap=True)
        want = {(r, c): 1 for r in range(2) for c in range(3)}
        assert cells(page, service, image_id) == want
        shot(page, shots, "review-phone-rectangle")
        # Back to painting: a drag paints only the cells it crosses.
        page.locator("#paint-mode [data-mode=cells]").tap()
        page.locator(".class-btn[data-class='2']").tap()
        touch_drag(page, cell_centre(page, 3, 0), cell_centre(page, 3, 1))
        save(page, tap=True)
        assert cells(page, service, image_id) == {**want, (3, 0): 2, (3, 1): 2}
        found = axe_violations(page)
        assert found == [], found
        assert not console.unexpected(), console.unexpected()
    finally:
        ctx.close()


def test_desktop_review_keeps_its_keyboard_help_and_the_rectangle_mode(
    browser: Any, service: Service, shots: Path
) -> None:
    pid, image_id = STATE["pid"], STATE["first"]
    ctx, page = new_page(browser, DESKTOP)
    try:
        sign_in(page, service)
        open_review(page, service, pid, image_id)
        assert page.locator(".shortcuts").is_visible()
        assert page.locator(".stage-hint .hint-mouse").is_visible()
        # The tools column sits beside the photo.
        stage, picker = box(page, "#stage"), box(page, "#paint-card .class-picker")
        assert picker["x"] > stage["x"] + stage["width"]
        page.locator("#paint-mode [data-mode=rect]").click()
        page.keyboard.press("4")  # Strappy
        (x0, y0), (x1, y1) = cell_centre(page, 2, 4), cell_centre(page, 3, 5)
        page.mouse.move(x0, y0)
        page.mouse.down()
        page.mouse.move(x1, y1, steps=6)
        page.mouse.up()
        page.locator(".toast:has-text('Filled 4 cells with Strappy')").wait_for()
        shot(page, shots, "review-desktop")
        # The mode switch is one radio group: one tab stop, the arrow keys switch.
        page.locator("#paint-mode [aria-checked=true]").focus()
        page.keyboard.press("ArrowLeft")
        assert page.locator("#paint-mode [data-mode=cells]").get_attribute("aria-checked") == "true"
        assert page.locator("#paint-mode [data-mode=rect]").get_attribute("tabindex") == "-1"
        save(page)
        saved = cells(page, service, image_id)
        assert all(saved[(r, c)] == 3 for r in (2, 3) for c in (4, 5)), saved
    finally:
        ctx.close()


@pytest.mark.parametrize("size", ["desktop", "phone"])
def test_gallery_photos_start_near_the_top(
    browser: Any, service: Service, shots: Path, size: str
) -> None:
    require_axe()
    viewport = PHONE if size == "phone" else DESKTOP
    ctx, page = new_page(browser, viewport, touch=size == "phone")
    try:
        sign_in(page, service)
        page.goto(f"{service.url}/#/p/{STATE['pid']}/gallery")
        page.wait_for_selector(".tile")
        # The gallery places its tiles itself (it is virtualised), so the first photo on
        # screen is the topmost tile, not the first in the page's order.
        tile = min(
            (b for t in page.locator(".tile").all() if (b := t.bounding_box()) is not None),
            key=lambda b: (b["y"], b["x"]),
        )
        # The first photo is whole in the first screen (it started 1400 px down at phone width).
        assert tile["y"] + tile["height"] <= viewport["height"] * 0.8, tile
        shot(page, shots, f"gallery-{size}")
        if size == "phone":
            assert page.locator("#f-tag").is_hidden()
            page.locator("#filters-toggle").tap()
            assert page.locator("#filters-toggle").get_attribute("aria-expanded") == "true"
            assert page.locator("#f-tag").is_visible()
            shot(page, shots, "gallery-phone-filters")
        else:
            assert page.locator("#filters-toggle").is_hidden()
            assert page.locator("#f-tag").is_visible()
        assert overflowing(page) == []
        found = axe_violations(page)
        assert found == [], found
    finally:
        ctx.close()


@pytest.mark.parametrize("size", ["desktop", "phone"])
def test_leaving_review_says_what_it_saved_and_undo_puts_the_cells_back(
    browser: Any, service: Service, shots: Path, size: str
) -> None:
    phone = size == "phone"
    pid = STATE["pid"]
    image_id = STATE["third"] if phone else STATE["second"]
    name = "IMG_0014.jpg" if phone else "IMG_0013.jpg"
    ctx, page = new_page(browser, PHONE if phone else DESKTOP, touch=phone)
    try:
        sign_in(page, service)
        # A reviewer's earlier label the stray edit paints over: Undo must bring it back.
        state = api(page, service, "GET", f"/images/{image_id}/cells")
        earlier = {"base_version": state["version"], "cells": [{"row": 0, "col": 0, "label": 2}]}
        put_json(page, service, f"/images/{image_id}/cells", earlier)
        open_review(page, service, pid, image_id)
        page.locator(".class-btn[data-class='0']").click()
        (x0, y0), (x1, y1) = cell_centre(page, 0, 0), cell_centre(page, 0, 2)
        if phone:
            touch_drag(page, (x0, y0), (x1, y1))
        else:
            page.mouse.move(x0, y0)
            page.mouse.down()
            page.mouse.move(x1, y1, steps=6)
            page.mouse.up()
        page.locator("#save-state.dirty").wait_for()
        # Leave by the navigation, without saving.
        if phone:
            page.locator("#menu-btn").tap()
            page.locator("#app-nav a[data-nav=gallery]").tap()
        else:
            page.locator("#app-nav a[data-nav=gallery]").click()
        note = page.locator(f".toast:has-text('Saved 3 cells on {name}')")
        note.wait_for()
        assert cells(page, service, image_id) == {(0, 0): 0, (0, 1): 0, (0, 2): 0}
        undo = note.locator("button:has-text('Undo')")
        assert undo.is_visible()
        shot(page, shots, f"leave-saved-{size}")
        undo.click()
        page.locator(f".toast:has-text('Undone: {name} has its previous cells again')").wait_for()
        assert cells(page, service, image_id) == {(0, 0): 2}
        # The previous cells are back as they were, and the history says who did what.
        history = api(page, service, "GET", f"/images/{image_id}/history")
        assert [e["new_label"] for e in history if (e["row"], e["col"]) == (0, 0)][:2] == [2, 0]
        shot(page, shots, f"leave-undone-{size}")
        # Open again: the screen shows the restored cells.
        open_review(page, service, pid, image_id)
        assert page.locator("#review-progress").inner_text().startswith("1 of")
    finally:
        ctx.close()


@pytest.mark.parametrize("size", ["desktop", "phone"])
def test_toasts_stack_capped_dismissable_and_off_the_tools(
    browser: Any, service: Service, shots: Path, size: str
) -> None:
    phone = size == "phone"
    viewport = PHONE if phone else DESKTOP
    ctx, page = new_page(browser, viewport, touch=phone)
    try:
        sign_in(page, service)
        open_review(page, service, STATE["pid"], STATE["first"])
        toasts = page.locator("#toasts .toast")
        for _ in range(3):
            page.keyboard.press("a")  # the human layer has nothing to accept: says why
        toasts.first.wait_for()
        assert toasts.count() == 1  # the same message again replaces the one showing
        page.keyboard.press("u")  # Unclassified is off here: says why
        page.locator("#fill-unreviewed").click()
        page.locator("#fill-unreviewed").click()  # nothing left to fill: says so
        page.keyboard.press("Control+z")
        page.keyboard.press("a")
        page.wait_for_timeout(300)  # the tools make room for the stack
        assert toasts.count() == 3
        assert toasts.last.inner_text().startswith("Choose a model's labels first")
        if phone:
            # The end of the page: the last tools rest clear of the messages.
            page.evaluate("window.scrollTo(0, document.documentElement.scrollHeight)")
            page.wait_for_timeout(200)
        covered = covered_by_toasts(page)
        assert covered == [], covered
        # The clear button, brought into view, can be pressed with the messages showing.
        if not phone:  # in the tools column, which scrolls on its own
            page.locator("#clear-review").scroll_into_view_if_needed()
            page.wait_for_timeout(200)
            assert covered_by_toasts(page) == []
        clear = box(page, "#clear-review")
        cx, cy = clear["x"] + clear["width"] / 2, clear["y"] + clear["height"] / 2
        on_top = page.evaluate(
            "([x, y]) => { const e = document.elementFromPoint(x, y);"
            " return e && (e.id || e.className); }",
            [cx, cy],
        )
        assert on_top == "clear-review", (on_top, clear)
        shot(page, shots, f"toasts-{size}")
        newest = toasts.last.element_handle()
        toasts.last.locator(".toast-close").click()
        assert newest.evaluate("e => e.isConnected") is False
        if phone:
            # The paint bar stays above the messages wherever the page is scrolled.
            page.evaluate("window.scrollTo(0, 0)")
            page.wait_for_timeout(200)
            bar = box(page, "#paint-card")
            stack = box(page, "#toasts")
            assert bar["y"] + bar["height"] <= stack["y"], (bar, stack)
    finally:
        ctx.close()


def test_u_says_why_when_unclassified_is_off_and_the_fill_button_fits_a_phone(
    browser: Any, service: Service, shots: Path
) -> None:
    ctx, page = new_page(browser, PHONE, touch=True)
    try:
        sign_in(page, service)
        open_review(page, service, STATE["pid"], STATE["first"])
        page.locator("#grid-canvas").focus()
        page.keyboard.press("u")
        note = page.locator(".toast:has-text('no Unclassified cells')")
        note.wait_for()
        assert "Settings" in note.inner_text() and "Allow Unclassified cells" in note.inner_text()
        shot(page, shots, "u-off-phone")
        # Where it is on, the longest fill button stays inside its card.
        body = {"name": "Unclassified bay", "grid_rows": ROWS, "grid_cols": COLS,
                "unclassified_cells": True}  # fmt: skip
        pid = api(page, service, "POST", "/projects", data=body)["id"]
        image_id = upload(page, service, pid, "IMG_0100.jpg", 9)
        open_review(page, service, pid, image_id)
        page.keyboard.press("u")
        fill, card = box(page, "#fill-unreviewed"), box(page, "#paint-card")
        assert "Unclassified" in page.locator("#fill-unreviewed").inner_text()
        assert fill["x"] + fill["width"] <= card["x"] + card["width"], (fill, card)
        assert overflowing(page) == []
        shot(page, shots, "fill-unclassified-phone")
    finally:
        ctx.close()


@pytest.mark.parametrize("size", ["desktop", "phone"])
def test_phone_width_screens_fit_and_keep_the_account_link(
    browser: Any, service: Service, shots: Path, size: str
) -> None:
    require_axe()
    phone = size == "phone"
    viewport = PHONE if phone else DESKTOP
    ctx, page = new_page(browser, viewport, touch=phone)
    try:
        sign_in(page, service)
        page.goto(f"{service.url}/#/p/{STATE['pid']}/settings")
        page.wait_for_selector(f".member-row[data-email='{LONG_EMAIL}']")
        assert overflowing(page) == []
        account = page.locator("header a.user")
        assert account.is_visible()
        link = box(page, "header a.user")
        assert link["x"] + link["width"] <= viewport["width"]
        remove = box(page, f".member-row[data-email='{LONG_EMAIL}'] button")
        assert remove["x"] + remove["width"] <= viewport["width"]
        shot(page, shots, f"settings-{size}", full=True)
        found = axe_violations(page)
        assert found == [], found
        # The new-project form: the Unclassified checkbox sits on its label's first line.
        page.goto(f"{service.url}/#/projects/new")
        page.wait_for_selector("#p-unclassified")
        assert overflowing(page) == []
        check = box(page, "#p-unclassified")
        text = box(page, "label:has(#p-unclassified) > span")
        assert abs(check["y"] - text["y"]) < 8, (check, text)
        assert check["x"] + check["width"] <= text["x"], (check, text)
        page.locator("#p-unclassified").scroll_into_view_if_needed()
        shot(page, shots, f"new-project-{size}")
        page.locator("label:has(#p-unclassified) > span").click()
        assert page.locator("#p-unclassified").is_checked()
        for route in ("projects", f"p/{STATE['pid']}/gallery", f"p/{STATE['pid']}/jobs"):
            page.goto(f"{service.url}/#/{route}")
            page.wait_for_selector("header a.user")
            page.wait_for_timeout(300)
            assert overflowing(page) == [], route
            assert page.locator("header a.user").is_visible(), route
    finally:
        ctx.close()
