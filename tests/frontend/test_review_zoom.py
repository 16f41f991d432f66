"""The review screen on a real photo, in a real browser against a real service and
worker: zoom into a 4624x2600 photo until the crops fetched are at the original's own
resolution, with the grid still on the pixels it was predicted from; hide the overlay
(nothing drawn, also at opacity 0); Shift+drag rectangle fill and "fill unreviewed";
an Unclassified cell left out of the cover (API and cover screen); the image tag changed
in place; the shown model version named and a near-chance warning; the merge dialog and
the stale state when the same user saved in another tab. Screenshots at 1440x900 and
390x844; SEAGRASS_SHOTS_COPY names a folder that gets a copy of each.

The photo is the shared underwater frame (904x470) enlarged to a 4624x2600 camera's
size: real seagrass content at the size the zoom has to handle.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.conftest import SAMPLE_PHOTO
from tests.frontend.conftest import Console, running_service, sign_in
from tests.frontend.server import Service
from tests.frontend.test_survey_loop import api, csrf
from tests.frontend.test_train_button import import_survey, tagged_folder_zip

pytestmark = [pytest.mark.browser, pytest.mark.timeout(600)]

ROWS, COLS = 5, 8
BIG = (4624, 2600)
CLASSES = ["Background", "Ferny", "Rounded", "Strappy"]
TINY = {"epochs": 1, "patch_size": 32, "batch_size": 8}
STATE: dict[str, Any] = {}
COPY_TO = os.environ.get("SEAGRASS_SHOTS_COPY", "")


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Service]:
    with running_service(tmp_path_factory.mktemp("review-zoom"), tiny_clip=False) as svc:
        yield svc


@pytest.fixture(scope="module")
def shots(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("review-shots")


def shot(page: Any, shots: Path, name: str, *, full: bool = False) -> Path:
    page.wait_for_timeout(200)  # the last frame and any region crop settle
    path = shots / f"{name}.png"
    page.screenshot(path=str(path), full_page=full)
    if COPY_TO:
        Path(COPY_TO).mkdir(parents=True, exist_ok=True)
        shutil.copy(path, Path(COPY_TO) / path.name)
    return path


def big_photo() -> bytes:
    from PIL import Image

    with Image.open(SAMPLE_PHOTO) as frame:
        big = frame.convert("RGB").resize(BIG, Image.Resampling.LANCZOS)
    out = io.BytesIO()
    big.save(out, format="JPEG", quality=88)
    return out.getvalue()


def put_json(page: Any, service: Service, path: str, body: Any, method: str = "PUT") -> Any:
    return api(
        page,
        service,
        method,
        path,
        data=json.dumps(body),
        headers={"Content-Type": "application/json"},
    )


def new_project(page: Any, service: Service, name: str) -> int:
    body = {"name": name, "grid_rows": ROWS, "grid_cols": COLS}
    project_id: int = api(page, service, "POST", "/projects", data=body)["id"]
    return project_id


def train(page: Any, service: Service, pid: int, seafeats: dict[str, Any]) -> None:
    """Press Train (through the API) and wait for the chain to succeed."""
    put_json(
        page, service, f"/projects/{pid}/train", {"simclr": TINY, "seafeats": seafeats}, "POST"
    )
    deadline = time.monotonic() + 400
    job = None
    while time.monotonic() < deadline:
        job = api(page, service, "GET", f"/projects/{pid}/train")["job"]
        if job and job["state"] in ("succeeded", "failed", "cancelled"):
            break
        page.wait_for_timeout(500)
    assert job and job["state"] == "succeeded", job


def set_opacity(page: Any, value: int) -> None:
    page.evaluate(
        """(v) => { const o = document.querySelector('#opacity'); o.value = String(v);
        o.dispatchEvent(new Event('input', { bubbles: true })); }""",
        value,
    )


def canvas_alpha(page: Any) -> int:
    """The largest alpha of any pixel of the grid canvas (0: nothing drawn)."""
    return int(
        page.evaluate(
            """() => { const c = document.querySelector('#grid-canvas');
            const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
            let m = 0; for (let i = 3; i < d.length; i += 4) if (d[i] > m) m = d[i]; return m; }"""
        )
    )


def cell_under(page: Any, x: float, y: float) -> tuple[int, int, float]:
    """The grid cell that shows screen point (x, y), from the photo's own on-screen box
    (the transformed display image) and the grid's split of the photo's pixels; and how
    many photo pixels the point is from the cell's nearest edge."""
    row, col, margin = page.evaluate(
        """([x, y, rows, cols, W, H]) => {
        const split = (n, k) => { const b = Math.floor(n / k), e = n % k, out = [];
          let s = 0; for (let i = 0; i < k; i++) { const t = s + b + (i < e ? 1 : 0);
          out.push([s, t]); s = t; } return out; };
        const r = document.querySelector('#zoom-layer img').getBoundingClientRect();
        const px = (x - r.left) / r.width * W, py = (y - r.top) / r.height * H;
        const xs = split(W, cols), ys = split(H, rows);
        const col = xs.findIndex(([a, b]) => px >= a && px < b);
        const row = ys.findIndex(([a, b]) => py >= a && py < b);
        const m = Math.min(px - xs[col][0], xs[col][1] - px, py - ys[row][0], ys[row][1] - py);
        return [row, col, m]; }""",
        [x, y, ROWS, COLS, *BIG],
    )
    return int(row), int(col), float(margin)


def wait_region(page: Any) -> None:
    """Until the crop shown is the one asked for the view as it rests now."""
    page.wait_for_timeout(300)  # past the zoom's wait for the view to rest
    page.wait_for_function(
        """() => { const r = document.querySelector('#zoom-layer img.region');
        const want = window.__seagrassPerf.regionWanted;
        return r && want && !r.hidden && r.complete && r.naturalWidth > 0
          && ['x', 'y', 'w', 'h', 'width'].every((k) => Number(r.dataset[k]) === want[k]); }"""
    )


def open_review(page: Any, service: Service, pid: int, image_id: int) -> None:
    page.goto(f"{service.url}/#/p/{pid}/review/{image_id}")
    page.wait_for_selector(f"#grid-canvas[data-ready='1'][data-image='{image_id}']")
    page.wait_for_function(
        "window.__seagrassPerf.marks['review:photo'] !== undefined", timeout=30_000
    )


def test_setup_project_model_and_photo(page: Any, service: Service, tmp_path: Path) -> None:
    sign_in(page, service)
    pid = new_project(page, service, "Zoom survey")
    # The setting, from the settings screen as a project admin would.
    page.goto(f"{service.url}/#/p/{pid}/settings")
    page.check("#p-unclassified")
    page.click("form button[type=submit]")
    page.wait_for_url("**/gallery")
    assert api(page, service, "GET", f"/projects/{pid}")["unclassified_cells"] is True
    import_survey(page, service, pid, tagged_folder_zip(tmp_path, 6, rows=ROWS, cols=COLS), 6)
    # A SeaFeats of one epoch on six small images serves the project.
    train(page, service, pid, TINY)
    serving = api(page, service, "GET", f"/projects/{pid}")["serving"]
    assert serving["version_id"] is not None
    uploaded = api(
        page,
        service,
        "POST",
        f"/projects/{pid}/images",
        multipart={
            "files": {"name": "luderick-4624.jpg", "mimeType": "image/jpeg", "buffer": big_photo()}
        },
    )
    (image_id,) = [f["image_id"] for f in uploaded["files"] if f["status"] == "stored"]
    assert api(page, service, "GET", f"/images/{image_id}")["width"] == BIG[0]
    put_json(page, service, f"/images/{image_id}/label", {"label": "Ferny"})
    deadline = time.monotonic() + 180
    preds: list[Any] = []
    while time.monotonic() < deadline and not preds:
        preds = api(page, service, "GET", f"/projects/{pid}/images/{image_id}/predictions")
        page.wait_for_timeout(500)
    assert preds, "the uploaded photo was never predicted"
    STATE.update(pid=pid, image_id=image_id, serving=serving, preds=preds)


def test_zoom_to_native_resolution_keeps_the_grid_registered(
    page: Any, service: Service, shots: Path
) -> None:
    pid, image_id = STATE["pid"], STATE["image_id"]
    open_review(page, service, pid, image_id)
    page.wait_for_selector("#shown-version:has-text('SeaFeats #')")
    page.wait_for_selector("#queue-reasons .chip")
    if page.locator("[data-reason=contradicts_label]").count():
        # Where the screen says the cells contradict the tag, it offers the tag they show.
        pred = next(
            p for p in STATE["preds"] if p["model_version_id"] == STATE["serving"]["version_id"]
        )
        labels = [label for row in pred["labels"] for label in row]
        major = max(range(4), key=labels.count)
        assert page.locator("#retag-majority").inner_text() == f"Tag as {CLASSES[major]}"
    shot(page, shots, "review-1440-fitted")
    # "Full detail": one photo pixel per screen pixel, from a crop of the original.
    page.click("#zoom-native")
    page.wait_for_selector("#zoom-level:has-text('100% of full detail')")
    wait_region(page)
    page.wait_for_timeout(400)
    shot(page, shots, "review-1440-full-detail")
    stage = page.locator("#stage").bounding_box()
    # Wheel over a point of the photo until the zoom stops growing.
    page.mouse.move(stage["x"] + stage["width"] * 0.4, stage["y"] + stage["height"] * 0.6)
    for _ in range(40):
        page.mouse.wheel(0, -300)
        if page.locator("#zoom-in").is_disabled():
            break
    assert page.locator("#zoom-in").is_disabled(), "the zoom never reached its limit"
    wait_region(page)
    region = page.evaluate(
        """() => { const r = document.querySelector('#zoom-layer img.region');
        return { ...r.dataset, naturalWidth: r.naturalWidth, naturalHeight: r.naturalHeight,
                 src: r.src }; }"""
    )
    w, h = int(region["w"]), int(region["h"])
    # Native resolution: one crop pixel per photo pixel, and a small box of the photo.
    assert region["naturalWidth"] == w and region["naturalHeight"] == h, region
    assert w < BIG[0] / 4, region
    assert float(page.evaluate("window.__seagrassPerf.regions.at(-1).naturalWidth")) == w
    # The server says so too.
    res = page.request.get(region["src"])
    assert res.ok and float(res.headers["x-region-scale"]) == 1.0
    level = page.locator("#zoom-level").inner_text()
    assert "% of full detail" in level and int(level.split("%")[0]) >= 100, level
    shot(page, shots, "review-1440-zoom-native")

    # Pan with the right button: the view moves and a new crop comes for it.
    before = page.evaluate("document.querySelector('#zoom-layer').style.transform")
    page.mouse.move(stage["x"] + 300, stage["y"] + 200)
    page.mouse.down(button="right")
    page.mouse.move(stage["x"] + 500, stage["y"] + 320, steps=5)
    page.mouse.up(button="right")
    after = page.evaluate("document.querySelector('#zoom-layer').style.transform")
    assert after != before
    page.wait_for_timeout(500)

    # Registration: a click where the photo shows cell (r, c) paints cell (r, c). Zoomed
    # in this far the view may hold no cell centre: click near a cell edge on purpose.
    sl, st, sw, sh = page.evaluate(
        """() => { const s = document.querySelector('#stage').getBoundingClientRect();
        return [s.left, s.top, s.width, s.height]; }"""
    )
    target = None
    for fx in (0.5, 0.3, 0.7, 0.15, 0.85):
        for fy in (0.5, 0.3, 0.7, 0.15, 0.85):
            x, y = sl + fx * sw, st + fy * sh
            row, col, margin = cell_under(page, x, y)
            if 2 <= margin <= 200:  # near an edge, yet clearly inside the cell
                target = (row, col, x, y)
                break
        if target:
            break
    assert target, "no point of the view near a cell edge"
    row, col, x, y = target
    page.keyboard.press("3")  # Rounded
    page.mouse.click(x, y)
    page.wait_for_selector("#save-state:has-text('1 unsaved change')")
    page.keyboard.press("Control+s")
    page.wait_for_selector("#save-state:has-text('Saved')")
    cells = api(page, service, "GET", f"/images/{image_id}/cells")["cells"]
    assert [(c["row"], c["col"], c["label"]) for c in cells] == [(row, col, 2)]
    STATE["zoom_cell"] = (row, col)
    page.keyboard.press("0")
    assert page.locator("#zoom-level").inner_text() == "Fitted"


def test_hide_overlay_and_opacity_zero_draw_nothing(page: Any, shots: Path) -> None:
    assert canvas_alpha(page) > 0
    page.keyboard.press("h")
    page.wait_for_timeout(100)
    assert canvas_alpha(page) == 0
    assert page.locator("#toggle-overlay").get_attribute("aria-pressed") == "true"
    shot(page, shots, "review-1440-overlay-hidden")
    page.click("#toggle-overlay")
    page.wait_for_timeout(100)
    assert canvas_alpha(page) > 0
    set_opacity(page, 0)
    page.wait_for_timeout(100)
    assert canvas_alpha(page) == 0, "opacity 0 still draws hatching or letters"
    set_opacity(page, 45)
    page.wait_for_timeout(100)
    assert canvas_alpha(page) > 0


def test_model_version_named_and_near_chance_warning(page: Any, service: Service) -> None:
    serving = STATE["serving"]
    shown = page.locator("#shown-version").inner_text()
    assert f"#{serving['version_id']}" in shown, shown
    # The rule itself, on chosen inputs (four classes: chance is 25 %).
    rule = page.evaluate(
        """async () => { const m = await import('/js/data.js');
        return [m.nearChance([0.26, 0.3, 0.28], 4) !== null, m.nearChance([0.9, 0.8], 4) !== null,
                m.nearChance([0.55, 0.6], 2) !== null]; }"""
    )
    assert rule == [True, False, True]
    # And on this photo's real prediction: shown exactly when its confidences are near chance.
    pred = next(p for p in STATE["preds"] if p["model_version_id"] == serving["version_id"])
    conf = [max(p) for row in pred["probs"] for p in row]
    mean = sum(conf) / len(conf)
    near = mean <= 0.25 + 0.15 * 0.75
    warning = page.locator("#chance-warning")
    assert warning.is_visible() is near, (mean, warning.inner_text())
    if near:
        assert "barely trained" in warning.inner_text()
    print(f"\nnear-chance check: mean confidence {mean:.3f} over {len(conf)} cells; warning {near}")


def test_rectangle_fill_unclassified_and_fill_unreviewed(
    page: Any, service: Service, shots: Path
) -> None:
    image_id = STATE["image_id"]
    box = page.locator("#grid-canvas").bounding_box()
    cw, ch = box["width"] / COLS, box["height"] / ROWS

    def at(r: float, c: float) -> tuple[float, float]:
        return box["x"] + (c + 0.5) * cw, box["y"] + (r + 0.5) * ch

    page.keyboard.press("4")  # Strappy
    page.keyboard.down("Shift")
    page.mouse.move(*at(1, 1))
    page.mouse.down()
    page.mouse.move(*at(2, 2), steps=3)
    page.mouse.move(*at(2, 3), steps=3)
    shot(page, shots, "review-1440-rectangle-dragging")
    page.mouse.up()
    page.keyboard.up("Shift")
    rect = {(r, c) for r in (1, 2) for c in (1, 2, 3)}
    zoom_cell = STATE["zoom_cell"]
    page.wait_for_selector(f"#review-progress:has-text('{len(rect | {zoom_cell})} of 40')")
    # One Unclassified cell (a fish in front of it), then the rest as Background.
    page.keyboard.press("u")
    taken = rect | {zoom_cell}
    hidden = next((r, c) for r in range(ROWS) for c in range(COLS) if (r, c) not in taken)
    page.mouse.click(*at(*hidden))
    page.keyboard.press("1")
    assert page.locator("#fill-unreviewed").inner_text() == "Fill unreviewed cells with Background"
    page.click("#fill-unreviewed")
    page.wait_for_selector("#review-progress:has-text('40 of 40')")
    shot(page, shots, "review-1440-filled")
    page.keyboard.press("Control+s")
    page.wait_for_selector("#save-state:has-text('Saved')")
    cells = {
        (c["row"], c["col"]): c["label"]
        for c in api(page, service, "GET", f"/images/{image_id}/cells")["cells"]
    }
    assert len(cells) == 40
    for rc in rect:
        assert cells[rc] == 3, rc
    assert cells[hidden] == -1
    assert cells[zoom_cell] == (3 if zoom_cell in rect else 2)
    rest = set(cells) - rect - {hidden, zoom_cell}
    assert {cells[rc] for rc in rest} == {0}
    STATE["cells"] = cells


def test_unclassified_cell_left_out_of_the_cover(page: Any, service: Service, shots: Path) -> None:
    pid, image_id = STATE["pid"], STATE["image_id"]
    cells = STATE["cells"]
    res = page.request.get(f"{service.url}/api/v1/projects/{pid}/exports/cover-images")
    assert res.ok
    import csv

    row = next(r for r in csv.DictReader(io.StringIO(res.text())) if r["image_id"] == str(image_id))
    assert row["cells_unclassified"] == "1"
    assert float(row["unclassified_pct"]) == 2.5
    classified = [v for v in cells.values() if v >= 0]
    assert len(classified) == 39
    for index, name in enumerate(CLASSES):
        expected = 100 * classified.count(index) / 39
        assert float(row[f"cover_pct_{name}"]) == pytest.approx(expected, abs=1e-3), name
    page.goto(f"{service.url}/#/p/{pid}/cover")
    page.wait_for_selector(".chart svg rect")
    assert "2.5% unclassified" in (page.locator(".chart").last.text_content() or "")
    shot(page, shots, "cover-1440-unclassified", full=True)


def test_change_the_image_tag_in_place(page: Any, service: Service, shots: Path) -> None:
    pid, image_id = STATE["pid"], STATE["image_id"]
    open_review(page, service, pid, image_id)
    assert page.locator("#image-tag").input_value() == "1"  # Ferny, as uploaded
    page.select_option("#image-tag", "0")
    page.wait_for_selector(".toast:has-text('Image tagged Background')")
    assert api(page, service, "GET", f"/images/{image_id}/label")["label"] == 0
    shot(page, shots, "review-1440-tag-changed")


def test_same_user_other_tab_is_not_another_reviewer(
    page: Any, service: Service, shots: Path, console: Console
) -> None:
    pid, image_id = STATE["pid"], STATE["image_id"]
    other = page.context.new_page()
    other.set_default_timeout(20_000)
    open_review(other, service, pid, image_id)
    other.keyboard.press("3")
    other.mouse.click(*_first_cell(other))
    other.keyboard.press("Control+s")
    other.wait_for_selector("#save-state:has-text('Saved')")
    # The first tab learns of it at once: never "Saved" while out of date.
    page.bring_to_front()
    page.wait_for_selector("#save-state.stale")
    text = page.locator("#save-state").inner_text()
    assert "Out of date" in text and "saved in your other tab" in text, text
    assert page.locator("#load-latest").is_visible()
    shot(page, shots, "review-1440-stale-tab")
    # "Load latest" takes the other tab's cells: up to date, and "Saved" again.
    page.click("#load-latest")
    page.wait_for_selector("#save-state.saved:has-text('Saved')")
    latest = api(page, service, "GET", f"/images/{image_id}/cells")["cells"]
    hidden = sum(1 for c in latest if c["label"] == -1)
    shown = page.locator("#pick-unclassified .count").inner_text()
    assert shown == (str(hidden) if hidden else ""), (shown, hidden)
    # The other tab saves once more; an edit here, saved: the merge dialog names the
    # other tab, not another reviewer.
    other.bring_to_front()
    other.keyboard.press("4")
    box = other.locator("#grid-canvas").bounding_box()
    other.mouse.click(box["x"] + box["width"] / COLS * 1.5, box["y"] + box["height"] / ROWS / 2)
    other.keyboard.press("Control+s")
    other.wait_for_selector("#save-state:has-text('Saved')")
    page.bring_to_front()
    page.wait_for_selector("#save-state.stale")
    console.allowed.append("status of 409")
    page.keyboard.press("2")
    box = page.locator("#grid-canvas").bounding_box()
    page.mouse.click(box["x"] + box["width"] - 5, box["y"] + box["height"] - 5)
    page.click("#save")
    dialog = page.locator("dialog[open]")
    dialog.wait_for()
    body = dialog.inner_text()
    assert "You saved this image in another tab or window" in body, body
    assert "Another reviewer" not in body and "other reviewer" not in body
    shot(page, shots, "review-1440-merge-own-tab")
    dialog.get_by_role("button", name="Merge and save").click()
    page.wait_for_selector("#save-state.saved:has-text('Saved')")
    other.close()


def _first_cell(page: Any) -> tuple[float, float]:
    box = page.locator("#grid-canvas").bounding_box()
    return box["x"] + box["width"] / COLS / 2, box["y"] + box["height"] / ROWS / 2


def test_phone_width_review_and_zoom(
    browser: Any, page: Any, service: Service, shots: Path
) -> None:
    pid, image_id = STATE["pid"], STATE["image_id"]
    context = browser.new_context(
        viewport={"width": 390, "height": 844},
        device_scale_factor=1,
        bypass_csp=True,
        storage_state=page.context.storage_state(),
        has_touch=True,
    )
    phone = context.new_page()
    phone.set_default_timeout(20_000)
    open_review(phone, service, pid, image_id)
    stage = phone.locator("#stage").bounding_box()
    assert stage["width"] <= 390
    shot(phone, shots, "review-390-fitted")
    phone.click("#zoom-native")
    wait_region(phone)
    phone.wait_for_timeout(400)
    region = phone.evaluate(
        """() => { const r = document.querySelector('#zoom-layer img.region');
        return { w: +r.dataset.w, nw: r.naturalWidth }; }"""
    )
    assert region["nw"] == region["w"], region
    shot(phone, shots, "review-390-zoom-native")
    # One column: the tools column has no box of its own, its cards stack below the photo.
    phone.locator(".review-side .card").first.scroll_into_view_if_needed()
    shot(phone, shots, "review-390-tools", full=True)
    context.close()
    assert csrf(page)


def test_no_console_errors(console: Console) -> None:
    assert console.unexpected() == []
