"""Uploads that survive people, the cover report with its map and every export, and the
accessibility of the main screens, in a real browser against a real service and worker.

An upload is cut off (the tab closed while batches are sending: the server stored some
files whose answers never reached the page), the page is reopened, offers to finish the
batch and finishes it with every image tagged with its folder's class; the cover report
shows totals and a map of sites coloured by seagrass cover; every export is downloaded
from the UI and read back (COCO with pycocotools, GeoJSON with a GeoJSON library); axe
finds no serious or critical violation. Screenshots at 1440x900 and 390x844.
"""

from __future__ import annotations

import csv
import io
import os
import shutil
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from PIL import Image as PILImage

from app.exports.registry import EXPORTS
from app.images.metadata import METADATA_COLUMNS
from tests.frontend.conftest import Console, watch_console
from tests.frontend.server import EMAIL, PASSWORD, Service
from tests.frontend.test_survey_loop import api, csrf

pytestmark = [pytest.mark.browser, pytest.mark.timeout(300)]

CLASSES = ["Background", "Ferny", "Rounded", "Strappy"]
ROWS, COLS = 2, 3
IMAGES = 10
SITES = {
    "North bank": (-27.380, 153.300),
    "Mud flat": (-27.392, 153.318),
    "Channel": (-27.401, 153.296),
}
DESKTOP = {"width": 1440, "height": 900}
PHONE = {"width": 390, "height": 844}
AXE_DIR = Path(os.environ.get("SEAGRASS_AXE_DIR", Path.home() / ".cache" / "seagrass-axe"))
AXE_JS = AXE_DIR / "node_modules" / "axe-core" / "axe.min.js"
STATE: dict[str, Any] = {}


@pytest.fixture(scope="module")
def context(browser: Any, console: Console) -> Iterator[Any]:
    ctx = browser.new_context(
        viewport=DESKTOP, device_scale_factor=1, bypass_csp=True, accept_downloads=True
    )
    ctx.set_default_timeout(20_000)

    ctx.on("page", lambda pg: watch_console(pg, console))
    yield ctx
    ctx.close()


def shot(page: Any, shots: Path, name: str, *, full: bool = False) -> None:
    page.wait_for_timeout(200)
    page.screenshot(path=str(shots / f"{name}.png"), full_page=full)


def phone_shot(browser: Any, context: Any, url: str, ready: str, shots: Path, name: str) -> Any:
    """The same screen, signed in as the same user, at phone size."""
    phone = browser.new_context(
        viewport=PHONE, device_scale_factor=1, bypass_csp=True,
        storage_state=context.storage_state(), is_mobile=True, has_touch=True,
    )  # fmt: skip
    pg = phone.new_page()
    pg.goto(url)
    pg.wait_for_selector(ready)
    shot(pg, shots, name, full=True)
    return phone, pg


def assert_fits(page: Any) -> None:
    """Nothing makes the page scroll sideways (the widest offenders are named)."""
    width = page.evaluate("document.documentElement.scrollWidth")
    wide = page.evaluate(
        """w => [...document.querySelectorAll('body *')]
            .filter(e => e.getBoundingClientRect().right > w + 1)
            .slice(0, 5).map(e => `${e.tagName}.${e.className?.baseVal ?? e.className}`
                                 + ` ${Math.round(e.getBoundingClientRect().right)}px`)""",
        PHONE["width"],
    )
    assert width <= PHONE["width"], f"the page scrolls sideways: {width}px wide; {wide}"


def survey_folder(root: Path) -> tuple[Path, dict[str, int]]:
    """A DeepSeagrass-style folder (one sub-folder per class), the truth's cells.csv in
    it (a table that is not image metadata) and a metadata CSV with sites and positions."""
    from ml.synthetic import make_survey

    survey = make_survey(root, images=IMAGES, seed=4, rows=ROWS, cols=COLS, cell_size=(32, 32))
    folder = survey.root
    shutil.copy(survey.cells_csv, folder / "cells.csv")
    names = list(SITES)
    lines = ["filename,site,latitude,longitude,depth"]
    for i, key in enumerate(survey.image_keys):
        site = names[i % len(names)]
        lat, lon = SITES[site]
        position = f"{lat + i * 0.0003:.5f},{lon - i * 0.0002:.5f}"
        lines.append(f"{Path(key).name},{site},{position},{1 + i}")
    (folder / "metadata.csv").write_text("\n".join(lines) + "\n")
    truth = {Path(k).name: CLASSES.index(Path(k).parent.name) for k in survey.image_keys}
    return folder, truth


def test_sign_in_and_project(context: Any, service: Service) -> None:
    page = context.new_page()
    page.goto(f"{service.url}/")
    page.fill("#email", EMAIL)
    page.fill("#password", PASSWORD)
    page.click("form button[type=submit]")
    page.wait_for_selector("text=New project")
    project = api(
        page, service, "POST", "/projects",
        data={"name": "Moreton Bay resurvey", "grid_rows": ROWS, "grid_cols": COLS},
    )  # fmt: skip
    STATE["pid"] = project["id"]
    STATE["page"] = page


def test_interrupted_upload_is_finished_after_reopening(
    context: Any,
    browser: Any,
    service: Service,
    shots: Path,
    console: Console,
    tmp_path_factory: Any,
) -> None:
    pid = STATE["pid"]
    folder, truth = survey_folder(tmp_path_factory.mktemp("survey"))
    page = STATE["page"]
    page.goto(f"{service.url}/#/p/{pid}/upload")
    page.wait_for_selector("#dropzone")
    page.evaluate("window.__seagrassUploadBatchFiles = 2")
    requests: list[Any] = []

    def cut_off(route: Any) -> None:
        # The first batch goes through; the later ones are left hanging, as when the tab
        # closes while they are on their way.
        requests.append(route)
        if len(requests) == 1:
            route.continue_()

    page.route("**/api/v1/projects/*/images", cut_off)
    page.set_input_files("#dir-input", str(folder))
    # cells.csv is not a metadata CSV; metadata.csv is, and it is checked before sending.
    page.wait_for_selector("#csv-name:has-text('metadata.csv')")
    page.wait_for_selector(f"#csv-check:has-text('{IMAGES} of {IMAGES} rows match')")
    assert "site, latitude, longitude, depth" in page.inner_text("#csv-check")
    # The card's help lists the columns the server reads.
    assert page.inner_text("#csv-columns") == ", ".join(METADATA_COLUMNS)
    # The folder names are the project's class names: folder-as-tag is on by itself.
    assert page.is_checked("#folder-tags")
    assert page.locator(".upload-item").count() == IMAGES
    page.click("#start-upload")
    page.wait_for_function("document.querySelectorAll('.upload-item.stored').length === 2")
    page.wait_for_function("document.querySelectorAll('.upload-item.uploading').length === 4")
    sending = page.locator(".upload-item.uploading .name").all_inner_texts()
    shot(page, shots, "16b-01-upload-sending")

    # Leaving while files are sending asks first.
    dialogs: list[str] = []

    def answer(dialog: Any) -> None:
        dialogs.append(dialog.type)
        dialog.accept()

    page.on("dialog", answer)
    reopened = context.new_page()
    page.close(run_before_unload=True)
    deadline = time.monotonic() + 10
    while not page.is_closed() and time.monotonic() < deadline:
        reopened.wait_for_timeout(100)  # lets Playwright deliver the dialog
    assert dialogs == ["beforeunload"], dialogs
    assert page.is_closed()
    # Reopening the page offers to finish the batch.
    page = reopened
    STATE["page"] = page
    # The server had received those batches and stored them; their answers were lost.
    for path in sending:
        file = folder.parent / path
        payload = {"name": file.name, "mimeType": "image/png", "buffer": file.read_bytes()}
        res = page.request.post(
            f"{service.url}/api/v1/projects/{pid}/images",
            multipart={"files": payload},
            headers={"X-CSRF-Token": csrf(page)},
        )
        # (Playwright may have let a held request through as the page closed.)
        assert res.ok and res.json()["files"][0]["status"] in ("stored", "duplicate"), res.text()
    stored = api(page, service, "GET", f"/projects/{pid}/images")["items"]
    assert len(stored) == 6
    assert sum(i["label"] is None for i in stored) == 4, "and were left untagged"
    page.goto(f"{service.url}/#/p/{pid}/upload")
    page.wait_for_selector("#resume-upload:not([hidden])")
    text = page.inner_text("#resume-text")
    assert f"2 of {IMAGES} files reached the server" in text, text
    shot(page, shots, "16b-02-upload-resume-offer")
    phone, _ = phone_shot(
        browser, context, f"{service.url}/#/p/{pid}/upload", "#resume-upload:not([hidden])",
        shots, "16b-02-upload-resume-offer-phone",
    )  # fmt: skip
    phone.close()
    page.set_input_files("#dir-input", str(folder))
    assert page.locator(".upload-item.stored:has-text('sent earlier')").count() == 2
    assert page.is_checked("#folder-tags")
    page.click("#start-upload")
    page.wait_for_selector("#to-gallery:not([hidden])", timeout=30_000)
    summary = page.inner_text("#upload-summary")
    assert f"{IMAGES - 2} tagged" in summary, summary
    # Files the server had stored without a tag answer DUPLICATE and get their tag now.
    duplicates = page.locator(".upload-item.duplicate")
    assert duplicates.count() >= 2
    for row in duplicates.all():
        assert "tagged" in row.locator(".why").inner_text()
    assert "rows matched" in page.inner_text("#csv-name")
    assert "so far" not in page.inner_text("#csv-name")
    assert "problem" not in page.inner_text("#csv-name"), page.inner_text("#csv-name")
    shot(page, shots, "16b-03-upload-finished", full=True)
    images = api(page, service, "GET", f"/projects/{pid}/images")["items"]
    assert len(images) == IMAGES
    assert {i["original_filename"]: i["label"] for i in images} == truth
    assert all(i["latitude"] is not None and i["site"] in SITES for i in images)
    assert page.evaluate(f"localStorage.getItem('seagrass.upload.{pid}')") is None
    STATE["truth"] = truth
    STATE["images"] = images

    # Uploading the same folder again stores nothing new: said plainly, not in green.
    page.goto(f"{service.url}/#/p/{pid}/gallery")
    page.goto(f"{service.url}/#/p/{pid}/upload")
    page.wait_for_selector("#resume-upload[hidden]", state="attached")
    page.set_input_files("#dir-input", str(folder))
    page.click("#start-upload")
    toast = page.locator(".toast:has-text('Upload finished: nothing new stored')").last
    toast.wait_for()
    assert f"{IMAGES} already in the project" in toast.inner_text()
    assert "ok" not in (toast.get_attribute("class") or "").split()
    console.allowed.append("ERR_")  # the requests cut off with the closed tab


def background_cells(filename: str) -> int:
    """How many cells of an image its review marks Background (so sites differ)."""
    return 1 + int(Path(filename).stem.split("_")[-1]) % 3


def review_every_cell(page: Any, service: Service) -> None:
    """Reviewed cells: each image its tag's class but its first few cells Background."""
    for image in STATE["images"]:
        background = background_cells(image["original_filename"])
        cells = [
            {"row": r, "col": c, "label": 0 if r * COLS + c < background else image["label"]}
            for r in range(ROWS)
            for c in range(COLS)
        ]
        api(
            page, service, "PUT", f"/images/{image['id']}/cells",
            data={"base_version": image["labels_version"], "cells": cells},
        )  # fmt: skip


def test_cover_report_with_totals_and_map(
    context: Any, browser: Any, service: Service, shots: Path
) -> None:
    pid = STATE["pid"]
    page = STATE["page"]
    review_every_cell(page, service)
    page.goto(f"{service.url}/#/p/{pid}/cover")
    page.wait_for_selector("#cover-map")
    assert "100.0%" in page.inner_text("#reviewed-share")
    assert f"{IMAGES * ROWS * COLS} labelled" in page.inner_text("#cell-counts")
    seagrass = [
        (ROWS * COLS - background_cells(name)) / (ROWS * COLS) * 100 if label else 0.0
        for name, label in STATE["truth"].items()
    ]
    expected = f"{sum(seagrass) / len(seagrass):.1f}%"
    assert expected in page.inner_text("#total-cover"), page.inner_text("#total-cover")
    assert "no model yet" in page.inner_text("#cover-model")
    # One large circle per site, coloured by its mean seagrass cover; one small per image.
    sites = page.locator("#cover-map circle.map-site")
    assert sites.count() == len(SITES)
    assert page.locator("#cover-map circle.map-image").count() == IMAGES
    assert page.locator("#geojson-empty").count() == 0  # every image has a position
    fills = {sites.nth(i).get_attribute("fill") for i in range(sites.count())}
    assert len(fills) == len(SITES), fills
    assert page.locator("#map-scale text").text_content().strip().endswith(("m", "km"))
    assert page.locator("#map-north text").text_content() == "N"
    # The per-image rows name the image tag.
    assert page.locator("#c-images ~ .chart text:has-text('tag Strappy')").count() >= 1
    shot(page, shots, "16b-04-cover-report", full=True)
    page.locator("#cover-map").screenshot(path=str(shots / "16b-05-cover-map.png"))
    phone, pg = phone_shot(
        browser, context, f"{service.url}/#/p/{pid}/cover", "#cover-map", shots,
        "16b-04-cover-report-phone",
    )  # fmt: skip
    assert_fits(pg)
    # At phone width the navigation is behind a menu button, and reachable.
    assert not pg.is_visible("a[data-nav=gallery]")
    pg.click("#menu-btn")
    pg.wait_for_selector("a[data-nav=gallery]", state="visible")
    assert pg.get_attribute("#menu-btn", "aria-expanded") == "true"
    shot(pg, shots, "16b-08-phone-menu-open")
    pg.click("a[data-nav=gallery]")
    pg.wait_for_selector(".tile")
    assert not pg.is_visible("a[data-nav=gallery]")
    phone.close()


def test_every_export_downloads_from_the_ui(context: Any, service: Service, shots: Path) -> None:
    import geojson
    from pycocotools.coco import COCO

    page = STATE["page"]
    links = page.locator("#export-list a[data-export]")
    kinds = [links.nth(i).get_attribute("data-export") for i in range(links.count())]
    assert sorted(kinds) == sorted(EXPORTS)
    for li in page.locator("#export-list li").all():
        assert len(li.locator(".muted").inner_text()) > 20, "each export says what it is for"
    files: dict[str, Path] = {}
    out = shots.parent / "16b-downloads"
    out.mkdir(parents=True, exist_ok=True)
    for kind in kinds:
        with page.expect_download() as info:
            page.click(f"#export-list a[data-export='{kind}']")
        download = info.value
        target = out / download.suggested_filename
        download.save_as(str(target))
        files[str(kind)] = target
    n_cells = IMAGES * ROWS * COLS
    truth = STATE["truth"]

    def rows(kind: str) -> list[dict[str, str]]:
        return list(csv.DictReader(io.StringIO(files[kind].read_text())))

    cells = rows("cells")
    assert len(cells) == n_cells and {r["source"] for r in cells} == {"human"}
    labels = {r["image"]: r["label"] for r in rows("image-labels")}
    assert labels == {name: CLASSES[label] for name, label in truth.items()}
    per_image = rows("cover-images")
    assert {r["image"]: r["image_label"] for r in per_image} == labels
    assert all(r["latitude"] and r["longitude"] for r in per_image)
    assert {r["site"] for r in rows("cover-sites")} == set(SITES)
    assert len(rows("coralnet")) == n_cells
    coco = COCO(str(files["coco"]))
    assert len(coco.getImgIds()) == IMAGES
    assert len(coco.getAnnIds()) == n_cells
    assert [c["name"] for c in coco.loadCats(coco.getCatIds())] == CLASSES
    collection = geojson.loads(files["geojson"].read_text())
    assert collection.is_valid, collection.errors()
    assert len(collection["features"]) == IMAGES
    for feature in collection["features"]:
        lon, lat = feature["geometry"]["coordinates"]
        assert -27.5 < lat < -27.3 and 153.2 < lon < 153.4
        assert feature["properties"]["site"] in SITES


def test_metadata_edited_in_the_gallery(
    context: Any, browser: Any, service: Service, shots: Path, console: Console
) -> None:
    pid = STATE["pid"]
    page = STATE["page"]
    page.goto(f"{service.url}/#/p/{pid}/gallery")
    page.wait_for_selector(".tile")
    page.select_option("#f-sort", "filename")
    # The gallery redraws in the new order a moment later: select only once it has.
    page.wait_for_selector(".tile[data-index='0']:has-text('img_0000')")
    page.locator(".tile[data-index='0']").click()
    page.keyboard.press("Shift+ArrowRight")
    page.keyboard.press("Shift+ArrowRight")
    page.click("#edit-metadata")
    dialog = page.locator("dialog[open]")
    assert "Metadata of 3 images" in dialog.inner_text()
    page.fill("#meta-site", "Seawall")
    page.fill("#meta-latitude", "95")
    shot(page, shots, "16b-06-gallery-metadata-dialog")
    dialog.get_by_role("button", name="Save").click()
    page.wait_for_selector(".toast:has-text('Latitude')")
    page.fill("#meta-latitude", "-27.385")
    page.locator("dialog[open]").get_by_role("button", name="Save").click()
    page.wait_for_selector(".toast:has-text('Saved the metadata of 3 images')")
    # The toast comes a moment before the dialog closes: wait, or the next click hits it.
    page.wait_for_selector("dialog[open]", state="detached")
    images = api(page, service, "GET", f"/projects/{pid}/images")["items"]
    edited = sorted(images, key=lambda i: i["original_filename"])[:3]
    assert all(i["site"] == "Seawall" and i["latitude"] == -27.385 for i in edited)
    assert all(i["longitude"] is not None for i in edited), "fields left empty are kept"
    # The gallery redraws after the dialog closes; count() does not wait for it.
    seawall = page.locator(".tile .site:has-text('Seawall')")
    seawall.nth(2).wait_for()
    assert seawall.count() == 3
    # One image: its values are shown and can be cleared.
    page.click("#select-none")
    page.locator(".tile[data-index='0']").click()
    page.click("#edit-metadata")
    assert "Metadata of img_0000.png" in page.locator("dialog[open]").inner_text()
    assert page.input_value("#meta-site") == "Seawall"
    page.fill("#meta-depth", "")
    page.locator("dialog[open]").get_by_role("button", name="Save").click()
    page.wait_for_selector(".toast:has-text('Saved the metadata of 1 image')")
    # The toast comes a moment before the dialog closes: wait, or the next click hits it.
    page.wait_for_selector("dialog[open]", state="detached")
    first = api(page, service, "GET", f"/images/{edited[0]['id']}")
    assert first["depth"] is None and first["site"] == "Seawall"
    shot(page, shots, "16b-07-gallery-after-edit")
    phone, _ = phone_shot(
        browser, context, f"{service.url}/#/p/{pid}/gallery", ".tile", shots, "16b-07-gallery-phone"
    )
    phone.close()


def test_same_named_files_show_their_folders(
    context: Any, service: Service, shots: Path, tmp_path_factory: Any
) -> None:
    """Two cameras both wrote img_0000.png: the gallery names each with its folder."""
    pid = STATE["pid"]
    page = STATE["page"]
    root = tmp_path_factory.mktemp("dupes") / "dive"
    for i, site in enumerate(["site-a", "site-b"]):
        (root / site).mkdir(parents=True)
        PILImage.new("RGB", (96, 64), (20 + 90 * i, 120, 60)).save(root / site / "img_0000.png")
    page.goto(f"{service.url}/#/p/{pid}/upload")
    page.wait_for_selector("#dropzone")
    page.set_input_files("#dir-input", str(root))
    page.click("#start-upload")
    page.locator(".toast:has-text('Upload finished: 2 stored')").last.wait_for()
    stored = api(page, service, "GET", f"/projects/{pid}/images")["items"]
    folders = sorted(i["folder"] for i in stored if i["folder"] and "site-" in i["folder"])
    assert folders == ["dive/site-a", "dive/site-b"]
    page.goto(f"{service.url}/#/p/{pid}/gallery")
    page.fill("#f-name", "img_0000")
    for folder in folders:
        page.wait_for_selector(f".tile .fname:has-text('{folder}/img_0000.png')")
    shot(page, shots, "16b-09-gallery-same-named-files")


# ---------------------------------------------------------------- accessibility

SCREENS = {
    "gallery": ("gallery", ".tile"),
    "upload": ("upload", "#dropzone"),
    "review": ("review", "#review-canvas, .review-stage, canvas"),
    "models": ("models", "h1"),
    "jobs": ("jobs", "h1"),
    "cover": ("cover", "#cover-map"),
}


def axe_violations(page: Any) -> list[str]:
    page.add_script_tag(path=str(AXE_JS))
    found = page.evaluate(
        """async () => (await axe.run(document, {resultTypes: ['violations']})).violations
            .filter(v => v.impact === 'serious' || v.impact === 'critical')
            .map(v => `${v.impact} ${v.id}: ${v.help} -> ` +
                 v.nodes.slice(0, 6).map(n => n.target.join(' ') + ' [' +
                   (n.any[0]?.message || '').slice(0, 90) + ']').join(' | '))"""
    )
    return list(found)


def require_axe() -> None:
    if AXE_JS.is_file():
        return
    message = (
        f"!!! axe-core is not installed at {AXE_JS}; run `bash tests/ensure_axe.sh` "
        "(needs npm). The accessibility checks are NOT being run. !!!"
    )
    if os.environ.get("CI") == "true":
        pytest.fail(message)
    pytest.skip(message)


def test_no_serious_accessibility_violations(browser: Any, service: Service) -> None:
    require_axe()
    pid = STATE["pid"]
    first = STATE["images"][0]["id"]
    found: dict[str, list[str]] = {}
    for size, viewport in (("desktop", DESKTOP), ("phone", PHONE)):
        ctx = browser.new_context(viewport=viewport, bypass_csp=True)
        page = ctx.new_page()
        page.goto(f"{service.url}/")
        page.wait_for_selector("#email")
        found[f"sign-in/{size}"] = axe_violations(page)
        page.fill("#email", EMAIL)
        page.fill("#password", PASSWORD)
        page.click("form button[type=submit]")
        page.wait_for_selector("text=New project")
        for name, (route, ready) in SCREENS.items():
            path = f"review/{first}" if name == "review" else route
            page.goto(f"{service.url}/#/p/{pid}/{path}")
            page.wait_for_selector(ready)
            page.wait_for_timeout(300)
            found[f"{name}/{size}"] = axe_violations(page)
        ctx.close()
    bad = {screen: v for screen, v in found.items() if v}
    assert not bad, "\n".join(f"{screen}: {v}" for screen, v in bad.items())
