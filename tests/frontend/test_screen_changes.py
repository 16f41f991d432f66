"""What survives moving between screens, in a real browser against a real service and
worker: an upload keeps sending in the background while you look at other screens (its
progress in a strip that stays on screen) and finishes with every image stored and
tagged; toasts of one screen are gone on the next, errors that matter stay until
dismissed; the gallery shows many thumbnails at 1280x720; a two-finger pinch (real
touch events) zooms a 4624x2600 photo down to the original's own pixels; and a model
whose confidences sit near chance says so, as does a stored prediction flagged unlike
the model's training photos. Screenshots at 1440x900 and 390x844.

The photo is the shared underwater frame (904x470) enlarged to a 4624x2600 camera's
size: real seagrass, but no more detail than the small frame holds.
"""

from __future__ import annotations

import io
import os
import shutil
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from PIL import Image as PILImage

from tests.conftest import SAMPLE_PHOTO
from tests.frontend.conftest import Console, watch_console
from tests.frontend.server import Service
from tests.frontend.test_review_zoom import BIG, big_photo, open_review, wait_region
from tests.frontend.test_survey_loop import api
from tests.frontend.test_train_button import sign_in
from tests.frontend.test_uploads_reports import axe_violations, require_axe

pytestmark = [pytest.mark.browser, pytest.mark.timeout(300)]

CLASSES = ["Background", "Ferny", "Rounded", "Strappy"]
DESKTOP = {"width": 1440, "height": 900}
PHONE = {"width": 390, "height": 844}
SMALL_LAPTOP = {"width": 1280, "height": 720}
GALLERY_IMAGES = 40
PINCH_ROWS, PINCH_COLS = 5, 8
STATE: dict[str, Any] = {}
COPY_TO = os.environ.get("SEAGRASS_SHOTS_COPY", "")


def watch(ctx: Any, console: Console) -> None:
    """Console errors and uncaught exceptions of every page of `ctx` go to `console`."""

    ctx.on("page", lambda pg: watch_console(pg, console))


@pytest.fixture(scope="module")
def context(browser: Any, console: Console) -> Iterator[Any]:
    ctx = browser.new_context(viewport=DESKTOP, device_scale_factor=1, bypass_csp=True)
    ctx.set_default_timeout(20_000)
    watch(ctx, console)
    STATE["console"] = console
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
    watch(ctx, STATE["console"])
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


# ---------------------------------------------------------------- background upload


def class_folders(root: Path, images: int, seed: int) -> tuple[Path, dict[str, int]]:
    """A survey folder with one sub-folder per class, and each file's true tag."""
    from ml.synthetic import make_survey

    survey = make_survey(root, images=images, seed=seed, rows=2, cols=3, cell_size=(32, 32))
    truth = {Path(k).name: CLASSES.index(Path(k).parent.name) for k in survey.image_keys}
    return survey.root, truth


class HeldUploads:
    """Upload requests held back by the test and let through one at a time: a slow
    network the test controls. Other requests to the same path (the gallery's image
    list) pass."""

    def __init__(self, page: Any) -> None:
        self.page = page
        self.held: list[Any] = []
        self.sent = 0
        page.route("**/api/v1/projects/*/images", self.handle)

    def handle(self, route: Any) -> None:
        if route.request.method != "POST":
            route.continue_()
            return
        self.held.append(route)

    def wait_held(self, count: int, timeout_s: float = 20) -> None:
        deadline = time.monotonic() + timeout_s
        while len(self.held) < count and time.monotonic() < deadline:
            self.page.wait_for_timeout(50)
        assert len(self.held) >= count, f"{len(self.held)} upload requests, not {count}"

    def release(self, count: int = 1) -> None:
        for _ in range(count):
            self.held.pop(0).continue_()
            self.sent += 1

    def drain_until(self, done: str, timeout_s: float = 60) -> None:
        """Let each request through as it comes, until selector `done` shows."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.held:
                self.release()
            if self.page.locator(done).count():
                return
            self.page.wait_for_timeout(100)
        raise AssertionError(f"{done} never showed; {self.sent} requests let through")

    def stop(self) -> None:
        self.page.unroute("**/api/v1/projects/*/images")


def strip_row(pid: int) -> str:
    return f"#upload-strip .upload-strip-row[data-project='{pid}']"


def test_upload_goes_on_while_other_screens_are_open(
    service: Service, shots: Path, tmp_path_factory: Any
) -> None:
    pid = STATE["upload_pid"]
    page = STATE["page"]
    folder, truth = class_folders(tmp_path_factory.mktemp("survey"), 8, seed=11)
    dialogs: list[str] = []
    page.on("dialog", lambda d: (dialogs.append(d.type), d.dismiss()))
    page.goto(f"{service.url}/#/p/{pid}/upload")
    page.wait_for_selector("#dropzone")
    page.evaluate("window.__seagrassUploadBatchFiles = 2")
    uploads = HeldUploads(page)
    page.set_input_files("#dir-input", str(folder))
    assert page.is_checked("#folder-tags")
    page.click("#start-upload")
    uploads.wait_held(2)  # two batches in flight
    uploads.release()
    page.wait_for_function("document.querySelectorAll('.upload-item.stored').length === 2")

    # Another screen while six files are still to send: nothing asks, nothing stops.
    page.click("a[data-nav=gallery]")
    page.wait_for_selector("#gallery-count:has-text('image')")
    row = page.locator(strip_row(pid))
    row.wait_for()
    assert "Uploading to Upload: 2 of 8 files" in row.inner_text(), row.inner_text()
    assert row.locator("a").get_attribute("href") == f"#/p/{pid}/upload"
    shot(page, shots, "16c-upload-strip-sending-1440")
    # The open gallery grows as the upload stores files, with their folder tags.
    page.wait_for_selector("#gallery-count:has-text('2 images · 2 tagged')")
    uploads.wait_held(1)
    uploads.release()
    page.wait_for_selector("#gallery-count:has-text('4 images · 4 tagged')")
    assert page.locator(".tile").count() == 4
    shot(page, shots, "16c-gallery-grows-during-upload-1440")
    assert "Uploading to Upload: 4 of 8 files" in row.inner_text(), row.inner_text()
    require_axe()
    found = axe_violations(page)
    assert not found, found
    page.click("a[data-nav=jobs]")
    page.wait_for_selector("h1:has-text('Jobs')")
    row.wait_for()
    uploads.drain_until(f"{strip_row(pid)}.finished")
    uploads.stop()
    text = row.inner_text()
    assert "Upload to Upload finished: 8 stored, 8 tagged with their folder's class" in text, text
    page.wait_for_selector(".toast:has-text('Upload finished: 8 stored')")
    assert dialogs == [], dialogs
    shot(page, shots, "16c-upload-strip-finished-1440")
    images = api(page, service, "GET", f"/projects/{pid}/images")["items"]
    assert {i["original_filename"]: i["label"] for i in images} == truth

    # Back on the upload screen: the same screen, each file's outcome, no strip.
    row.locator("a").click()
    page.wait_for_selector(".upload-item.stored")
    assert page.locator(".upload-item.stored").count() == 8
    assert "8 stored · 8 tagged" in page.inner_text("#upload-summary")
    assert page.locator("#upload-strip").count() == 0
    STATE["upload_truth"] = truth


def test_upload_goes_on_at_phone_width(
    browser: Any, context: Any, service: Service, shots: Path, tmp_path_factory: Any
) -> None:
    pid = STATE["upload_pid"]
    folder, truth = class_folders(tmp_path_factory.mktemp("phone-survey"), 3, seed=12)
    ctx = new_context(browser, context, PHONE, is_mobile=True, has_touch=True)
    phone = ctx.new_page()
    phone.goto(f"{service.url}/#/p/{pid}/upload")
    phone.wait_for_selector("#dropzone")
    phone.evaluate("window.__seagrassUploadBatchFiles = 1")
    uploads = HeldUploads(phone)
    phone.set_input_files("#dir-input", str(folder))
    phone.click("#start-upload")
    uploads.wait_held(2)
    phone.click("#menu-btn")
    phone.click("a[data-nav=gallery]")
    phone.wait_for_selector(".tile")
    row = phone.locator(strip_row(pid))
    row.wait_for()
    assert "0 of 3 files" in row.inner_text()
    shot(phone, shots, "16c-upload-strip-sending-390")
    uploads.drain_until(f"{strip_row(pid)}.finished")
    uploads.stop()
    assert "finished: 3 stored" in row.inner_text()
    shot(phone, shots, "16c-upload-strip-finished-390")
    ctx.close()
    images = api(STATE["page"], service, "GET", f"/projects/{pid}/images")["items"]
    labels = {i["original_filename"]: i["label"] for i in images}
    assert len(images) == 8 + 3
    assert all(labels[name] == label for name, label in truth.items())


# ---------------------------------------------------------------- toasts


def visible_toasts(page: Any) -> list[str]:
    return [t.strip() for t in page.locator("#toasts .toast .toast-text").all_inner_texts()]


def upload_that_never_arrives(page: Any, service: Service, pid: int) -> None:
    """Start uploading one file whose request the network drops."""
    page.goto(f"{service.url}/#/p/{pid}/upload")
    page.wait_for_selector("#dropzone")
    page.route(
        "**/api/v1/projects/*/images",
        lambda r: r.abort() if r.request.method == "POST" else r.continue_(),
    )
    page.set_input_files(
        "#file-input",
        files=[{"name": "lost.png", "mimeType": "image/png", "buffer": png((9, 9, 9))}],
    )
    page.click("#start-upload")


def test_toasts_belong_to_their_screen(
    browser: Any, context: Any, service: Service, shots: Path, console: Console
) -> None:
    pid = STATE["upload_pid"]
    page = STATE["page"]
    image_id = api(page, service, "GET", f"/projects/{pid}/images")["items"][0]["id"]
    page.goto(f"{service.url}/#/p/{pid}/review/{image_id}")
    page.wait_for_selector(f"#grid-canvas[data-ready='1'][data-image='{image_id}']")
    page.click("#fill-unreviewed")
    page.wait_for_selector(".toast:has-text('Filled 6 unreviewed cells')")
    # Leaving the review: its toast goes; the one about saving on the way (with its
    # Undo) is the new screen's, and an "ok" toast goes by itself.
    page.click("a[data-nav=gallery]")
    page.wait_for_selector(".toast:has-text('Saved 6 cells on')")
    assert not any("Filled" in t for t in visible_toasts(page)), visible_toasts(page)
    ok = page.locator(".toast.ok:has-text('Saved 6 cells on')")
    ok.wait_for(state="detached", timeout=15_000)
    # A toast said just before a screen change belongs to the screen it leads to.
    page.goto(f"{service.url}/#/p/{pid}/settings")
    page.wait_for_selector("form button[type=submit]")
    page.click("form button[type=submit]")
    page.wait_for_url("**/gallery")
    page.wait_for_selector(".toast:has-text('Project saved')")

    # An error that matters (files that never reached the server) stays across screens
    # until dismissed.
    console.allowed.append("ERR_FAILED")
    upload_that_never_arrives(page, service, pid)
    sticky = page.locator(".toast.sticky:has-text('did not reach the server')")
    sticky.wait_for()
    page.unroute("**/api/v1/projects/*/images")
    page.click("a[data-nav=models]")
    page.wait_for_selector("h1:has-text('Models')")
    page.click("a[data-nav=gallery]")
    page.wait_for_selector(".tile")
    page.wait_for_timeout(7_500)  # longer than any passing toast lasts
    assert sticky.is_visible()
    shot(page, shots, "16c-toast-sticky-error-1440")
    require_axe()
    found = axe_violations(page)
    assert not found, found
    sticky.get_by_role("button", name="Dismiss this message").click()
    sticky.wait_for(state="detached")
    assert visible_toasts(page) == []

    # At phone width: the same rule, and the dismiss button within reach.
    ctx = new_context(browser, context, PHONE, is_mobile=True, has_touch=True)
    phone = ctx.new_page()
    upload_that_never_arrives(phone, service, pid)
    phone.locator(".toast.sticky").wait_for()
    phone.click("#menu-btn")
    phone.click("a[data-nav=jobs]")
    phone.wait_for_selector("h1:has-text('Jobs')")
    assert phone.locator(".toast.sticky").is_visible()
    box = phone.locator(".toast.sticky .toast-close").bounding_box()
    assert box and box["x"] + box["width"] <= PHONE["width"]
    shot(phone, shots, "16c-toast-sticky-error-390")
    ctx.close()


# ---------------------------------------------------------------- review: pinch and chance


# A stored prediction's novelty (ml.novelty), as a model trained on synthetic surveys
# answers for this real photo: further than every training photo.
FLAGGED = {
    "status": "unusual",
    "flagged": True,
    "percentile": 100.0,
    "distance": 5.83,
    "threshold_percentile": 99.0,
    "reason": None,
    "models": {
        "seafeats": {
            "distance": 5.83,
            "percentile": 100.0,
            "threshold_distance": 1.96,
            "training_images": 24,
            "flagged": True,
        }
    },
}


def near_chance_model(service: Service, pid: int, image_id: int, tmp: Path) -> list[float]:
    """An active SeaFeats version with a stored prediction whose confidences sit near a
    guess among four classes (what an untrained model answers); its per-cell maxima."""
    import numpy as np

    from app.db import create_db_engine, make_sessionmaker, utcnow
    from app.models import load_all_models
    from app.predictions.service import upsert_prediction
    from app.storage import LocalStorage
    from tests.support.factories import add_model_version

    load_all_models()  # the foreign keys between tables resolve
    engine = create_db_engine(service.env["SEAGRASS_DATABASE_URL"])
    store = LocalStorage(Path(service.env["SEAGRASS_STORAGE_DIR"]))
    probs = np.random.default_rng(16).dirichlet([60.0] * len(CLASSES), size=PINCH_ROWS * PINCH_COLS)
    try:
        with make_sessionmaker(engine)() as session:
            version = add_model_version(session, store, tmp, pid, status="active")
            version.promoted_at = utcnow()
            upsert_prediction(session, image_id, version.id, PINCH_ROWS, PINCH_COLS, probs, FLAGGED)
            session.commit()
    finally:
        engine.dispose()
    # As stored: rounded to five places.
    return [round(float(p.max()), 5) for p in probs]


NO_PHOTO = (
    f"!!! the shared underwater photo is missing ({SAMPLE_PHOTO}): the pinch zoom and "
    "near-chance review tests are NOT being run. !!!"
)


def review_photo() -> tuple[int, int]:
    """(project id, image id) of the 4624x2600 photo; skips loudly without it."""
    if "pinch_image" not in STATE:
        pytest.skip(NO_PHOTO)
    return STATE["pinch_pid"], STATE["pinch_image"]


def test_setup_review_photo(service: Service, tmp_path: Path) -> None:
    if not SAMPLE_PHOTO.is_file():
        pytest.skip(NO_PHOTO)
    page = STATE["page"]
    body = {"name": "Pinch survey", "grid_rows": PINCH_ROWS, "grid_cols": PINCH_COLS}
    pid = api(page, service, "POST", "/projects", data=body)["id"]
    photo = {"name": "luderick-4624.jpg", "mimeType": "image/jpeg", "buffer": big_photo()}
    uploaded = api(page, service, "POST", f"/projects/{pid}/images", multipart={"files": photo})
    (image_id,) = [f["image_id"] for f in uploaded["files"] if f["status"] == "stored"]
    assert api(page, service, "GET", f"/images/{image_id}")["width"] == BIG[0]
    STATE["conf"] = near_chance_model(service, pid, image_id, tmp_path)
    STATE.update(pinch_pid=pid, pinch_image=image_id)


def pinch(cdp: Any, cx: float, cy: float, start: float, end: float, steps: int = 10) -> None:
    """Two fingers on (cx, cy), `start` px apart, moving to `end` px apart: real touch
    events, as a phone or touch screen sends them."""

    def points(d: float) -> list[dict[str, float]]:
        return [{"x": cx - d / 2, "y": cy, "id": 0}, {"x": cx + d / 2, "y": cy, "id": 1}]

    cdp.send("Input.dispatchTouchEvent", {"type": "touchStart", "touchPoints": points(start)})
    for k in range(1, steps + 1):
        d = start + (end - start) * k / steps
        cdp.send("Input.dispatchTouchEvent", {"type": "touchMove", "touchPoints": points(d)})
    cdp.send("Input.dispatchTouchEvent", {"type": "touchEnd", "touchPoints": []})


def detail_percent(page: Any) -> int:
    level = page.locator("#zoom-level").inner_text()
    return 0 if level == "Fitted" else int(level.split("%")[0])


class Fingers:
    """Two-finger touch on the review photo of a context with touch: where on the stage,
    and how far apart the fingers start and end a pinch."""

    def __init__(self, ctx: Any, page: Any) -> None:
        self.page = page
        self.cdp = ctx.new_cdp_session(page)
        stage = page.locator("#stage").bounding_box()
        # Over the seagrass below the fish, right of centre; both fingers on the photo.
        self.cx = stage["x"] + stage["width"] * 0.78
        self.cy = stage["y"] + stage["height"] * 0.78
        # Small pinches, as a hand zooms: each spreads the fingers 1.6x.
        self.spread = min(1.6 * (stage["x"] + stage["width"] - self.cx), 240)

    def pinch_in(self) -> int:
        pinch(self.cdp, self.cx, self.cy, self.spread / 1.6, self.spread)
        return detail_percent(self.page)

    def pinch_out(self) -> int:
        pinch(self.cdp, self.cx, self.cy, self.spread, self.spread / 1.6)
        return detail_percent(self.page)


def touch_review(browser: Any, context: Any, service: Service, size: str) -> tuple[Any, Any]:
    """(context, page): the review photo opened fitted, on a touch screen of `size`."""
    pid, image_id = review_photo()
    viewport = DESKTOP if size == "1440" else PHONE
    ctx = new_context(browser, context, viewport, has_touch=True, is_mobile=size == "390")
    page = ctx.new_page()
    open_review(page, service, pid, image_id)
    assert page.locator("#zoom-level").inner_text() == "Fitted"
    return ctx, page


@pytest.mark.parametrize("size", ["1440", "390"])
def test_pinch_zooms_in_and_out(
    browser: Any, context: Any, service: Service, shots: Path, size: str
) -> None:
    ctx, page = touch_review(browser, context, service, size)
    regions: list[str] = []
    page.on("request", lambda r: regions.append(r.url) if "/region?" in r.url else None)
    fingers = Fingers(ctx, page)
    first = fingers.pinch_in()
    second = fingers.pinch_in()
    assert 0 < first < second, (first, second)
    # A crop of the original comes for the zoomed view.
    wait_region(page)
    assert regions, "no region of the original was asked for"
    # The two fingers zoomed; the first finger down painted nothing.
    assert page.locator("#save-state").inner_text() == "Saved"
    assert api(page, service, "GET", f"/images/{STATE['pinch_image']}/cells")["cells"] == []
    page.keyboard.press("h")
    wait_region(page)
    shot(page, shots, f"16c-review-pinch-in-{size}-no-grid")
    page.keyboard.press("h")
    # Fingers moving together zoom back out.
    assert fingers.pinch_out() < second
    print(f"\npinch at {size}: {first}% then {second}% of full detail")
    ctx.close()


@pytest.mark.parametrize("size", ["1440", "390"])
def test_pinch_down_to_the_originals_own_pixels(
    browser: Any, context: Any, service: Service, shots: Path, size: str
) -> None:
    ctx, page = touch_review(browser, context, service, size)
    fingers = Fingers(ctx, page)
    levels = [fingers.pinch_in()]
    while levels[-1] < 100 and len(levels) < 12:
        levels.append(fingers.pinch_in())
    assert levels == sorted(levels), levels
    # One screen pixel shows at most one photo pixel: the crop asked for is the
    # original's own pixels, and the server says it did not scale them.
    assert levels[-1] >= 100, levels
    wait_region(page)
    region = page.evaluate(
        """() => { const r = document.querySelector('#zoom-layer img.region');
        return { ...r.dataset, naturalWidth: r.naturalWidth, src: r.src }; }"""
    )
    assert int(region["naturalWidth"]) == int(region["w"]) == int(region["width"]), region
    assert int(region["w"]) < BIG[0] / 4, region
    res = page.request.get(region["src"])
    assert res.ok and float(res.headers["x-region-scale"]) == 1.0
    shot(page, shots, f"16c-review-pinch-native-{size}")
    # Without the grid: the photo's own pixels.
    page.keyboard.press("h")
    page.wait_for_timeout(150)
    shot(page, shots, f"16c-review-pinch-native-{size}-no-grid")
    print(f"\npinch at {size}: {levels}% of full detail; crop {region['w']}x{region['h']}")
    ctx.close()


def test_near_chance_confidences_carry_a_warning(
    browser: Any, context: Any, service: Service, shots: Path
) -> None:
    pid, image_id = review_photo()
    conf = STATE["conf"]
    mean = sum(conf) / len(conf)
    assert mean < 0.25 + 0.15 * 0.75, mean  # the rule's own bound: near chance
    expected = (
        f"Model barely trained: its confidence averages {round(mean * 100)}%, close to the "
        "25% of a guess among 4 classes."
    )
    for size, viewport in (("1440", DESKTOP), ("390", PHONE)):
        ctx = new_context(browser, context, viewport)
        page = ctx.new_page()
        open_review(page, service, pid, image_id)
        warning = page.locator("#chance-warning")
        warning.wait_for()
        assert warning.inner_text().startswith(expected), warning.inner_text()
        assert "SeaFeats #" in page.inner_text("#shown-version")
        shot(page, shots, f"16c-review-near-chance-{size}", full=size == "390")
        if size == "1440":
            require_axe()
            found = axe_violations(page)
            assert not found, found
        ctx.close()


def test_a_photo_unlike_the_training_photos_carries_a_warning(
    browser: Any, context: Any, service: Service, shots: Path
) -> None:
    pid, image_id = review_photo()
    stored = api(STATE["page"], service, "GET", f"/projects/{pid}/images/{image_id}/predictions")
    assert stored[0]["novelty"] == FLAGGED
    for size, viewport in (("1440", DESKTOP), ("390", PHONE)):
        ctx = new_context(browser, context, viewport)
        page = ctx.new_page()
        open_review(page, service, pid, image_id)
        warning = page.locator("#novelty-warning")
        warning.wait_for()
        text = warning.inner_text()
        assert text.startswith(
            "Unlike the training photos: this photo is further from the "
            "photos the model learnt from than any of them"
        ), text
        assert "flagged past 99 %" in text
        box = warning.bounding_box()
        assert box and box["x"] + box["width"] <= viewport["width"]
        path = shot(page, shots, f"16d-review-unlike-training-{size}", full=size == "390")
        if COPY_TO:
            Path(COPY_TO).mkdir(parents=True, exist_ok=True)
            shutil.copy(path, Path(COPY_TO) / path.name)
        if size == "1440":
            require_axe()
            found = axe_violations(page)
            assert not found, found
        ctx.close()


def test_no_console_errors(console: Console) -> None:
    assert console.unexpected() == []
