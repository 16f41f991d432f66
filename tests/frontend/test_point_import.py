"""Point import in a real browser: a CoralNet export chosen on the Upload screen opens
the mapping dialog (codes, counts, bad rows), the confirmed mapping stores the cells,
the next import offers the same mapping, and an unreadable file says what to do. And
the Models screen's ONNX download gives a file onnxruntime opens."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import onnxruntime as ort
import pytest

from app.config import Settings
from app.db import create_db_engine, make_sessionmaker
from app.models import load_all_models
from app.storage import get_storage
from tests.frontend.conftest import Console, sign_in
from tests.frontend.server import Service
from tests.frontend.test_survey_loop import api, shot
from tests.frontend.test_train_button import import_survey, tagged_folder_zip
from tests.frontend.test_uploads_reports import axe_violations, require_axe
from tests.support.factories import CLASSES, add_model_version

pytestmark = [pytest.mark.browser, pytest.mark.timeout(300)]

ROWS, COLS = 2, 3  # 32 px cells: the survey photos are 96 x 64


def _coralnet(names: list[str]) -> bytes:
    a, b = names[0], names[1]
    lines = [
        "Name,Date,Row,Column,Label",
        f"{a},2024-03-01,10,10,Sand",  # a (0, 0)
        f"{a},2024-03-01,10,40,SG_Strap",  # a (0, 1)
        f"{a},2024-03-01,40,40,SG_Strap",  # a (1, 1)
        f"{a},2024-03-01,40,70,Off",  # a (1, 2): skipped
        f"{b},2024-03-01,10,10,SG_Strap",  # b (0, 0): a tie between Strappy and Background
        f"{b},2024-03-01,12,12,Sand",
        "not-in-project.jpg,2024-03-01,5,5,Sand",
        f"{a},2024-03-01,10,10,Sand",  # duplicate of the first point
    ]
    return ("\n".join(lines) + "\n").encode()


def _signed_in(page: Any, service: Service) -> None:
    """Sign in unless this module's page already is (the tests share one page)."""
    page.goto(f"{service.url}/")
    page.locator("#email").or_(page.get_by_text("New project")).first.wait_for()
    if page.locator("#email").count():
        sign_in(page, service)


def _choose(page: Any, name: str, data: bytes) -> None:
    page.set_input_files(
        "#points-input", files=[{"name": name, "mimeType": "text/csv", "buffer": data}]
    )


def test_mapping_dialog_imports_coralnet_points(
    page: Any, service: Service, shots: Path, tmp_path: Path, console: Console
) -> None:
    _signed_in(page, service)
    pid = api(
        page, service, "POST", "/projects",
        data={"name": "Points", "grid_rows": ROWS, "grid_cols": COLS},
    )["id"]  # fmt: skip
    import_survey(page, service, pid, tagged_folder_zip(tmp_path, 4), 4)
    images = api(page, service, "GET", f"/projects/{pid}/images")
    items = images["items"] if isinstance(images, dict) else images
    items.sort(key=lambda item: item["id"])
    names = [item["original_filename"] for item in items]
    data = _coralnet(names)

    page.goto(f"{service.url}/#/p/{pid}/upload")
    page.locator("#points-card").wait_for()
    shot(page, shots, "60-points-card", full=True)
    _choose(page, "coralnet-annotations.csv", data)
    dialog = page.locator("dialog[open]")
    dialog.locator("#code-table").wait_for()
    summary = dialog.locator("#points-summary").inner_text()
    assert "CoralNet annotation export with 8 rows" in summary
    assert "6 points fall on 2 images" in summary
    rows = dialog.locator("#code-table tbody tr")
    assert rows.count() == 3
    counts = {
        rows.nth(i).locator("td").nth(0).inner_text(): rows.nth(i).locator("td").nth(1).inner_text()
        for i in range(3)
    }
    assert counts == {"Sand": "2", "SG_Strap": "3", "Off": "1"}
    # No class is called Sand or SG_Strap: every code starts as skip until chosen.
    for code in ("Sand", "SG_Strap", "Off"):
        assert dialog.locator(f"select[data-code='{code}']").input_value() == "skip"
    problems = dialog.locator("#point-problems")
    assert "2 rows will be left out" in problems.inner_text()
    assert "no image named 'not-in-project.jpg'" in problems.inner_text()
    assert "duplicate of line 2" in problems.inner_text()
    shot(page, shots, "61-points-mapping-dialog")

    import_button = dialog.locator(".dlg-foot .btn.primary")
    assert import_button.is_disabled()
    assert import_button.inner_text() == "Choose a class for a label code first"
    dialog.locator("select[data-code='Sand']").select_option("Background")
    dialog.locator("select[data-code='SG_Strap']").select_option("Strappy")
    shot(page, shots, "62-points-mapping-chosen")
    require_axe()
    found = axe_violations(page)  # the open dialog and the screen under it
    assert not found, found
    assert import_button.inner_text() == "Import 5 points"  # Off stays skipped
    import_button.click()

    result = page.locator("#point-result")
    result.wait_for()
    text = page.locator("#point-result-summary").inner_text()
    assert "3 cells on 1 image now carry the imported labels, from 5 points" in text
    ties = page.locator("#point-ties")
    assert "1 cell with a tie" in ties.inner_text()
    assert "row 1, column 1" in ties.inner_text()  # open: a few ties are listed at once
    shot(page, shots, "63-points-imported")
    page.locator("dialog[open] button", has_text="OK").click()

    cells = api(page, service, "GET", f"/images/{items[0]['id']}/cells")["cells"]
    stored = {(c["row"], c["col"]): (c["label"], c["source"]) for c in cells}
    assert stored == {(0, 0): (0, "human"), (0, 1): (3, "human"), (1, 1): (3, "human")}
    assert len({c["point_import_id"] for c in cells}) == 1
    assert api(page, service, "GET", f"/images/{items[1]['id']}/cells")["cells"] == []

    # The next import of the project offers the same choices.
    _choose(page, "coralnet-annotations.csv", data)
    dialog = page.locator("dialog[open]")
    dialog.locator("#code-table").wait_for()
    assert dialog.locator("select[data-code='Sand']").input_value() == "Background"
    assert dialog.locator("select[data-code='SG_Strap']").input_value() == "Strappy"
    assert dialog.locator("select[data-code='Off']").input_value() == "skip"
    assert dialog.locator("#code-table").inner_text().count("as last time") == 3
    shot(page, shots, "64-points-mapping-remembered")
    dialog.locator("button", has_text="Cancel").click()
    page.locator("text=Nothing was imported.").wait_for()

    # A file saved in the wrong encoding: refused, with what to do.
    console.allowed.append("422")
    _choose(page, "latin1.csv", "Name,Row,Column,Label\nphoto-é.jpg,1,1,Sand\n".encode("latin-1"))
    error = page.locator(".toast.bad", has_text="could not be read")
    error.wait_for()
    assert "save it as 'CSV UTF-8'" in error.inner_text()
    shot(page, shots, "65-points-bad-encoding")
    assert console.unexpected() == []


def test_models_screen_downloads_a_version_as_onnx(
    page: Any, service: Service, shots: Path, tmp_path: Path
) -> None:
    _signed_in(page, service)
    pid = api(
        page, service, "POST", "/projects",
        data={"name": "ONNX", "grid_rows": 2, "grid_cols": 3},
    )["id"]  # fmt: skip
    # A version with a real bundle, written where the running service reads it.
    store = get_storage(Settings(storage_dir=service.root / "files", data_dir=service.root))
    load_all_models()
    engine = create_db_engine(f"sqlite:///{service.root / 'seagrass.db'}")
    try:
        with make_sessionmaker(engine)() as session:
            version = add_model_version(session, store, tmp_path, pid, kind="seaclip")
            version_id = version.id
    finally:
        engine.dispose()
    page.goto(f"{service.url}/#/p/{pid}/models")
    button = page.locator("#download-onnx")
    button.wait_for()
    # The service exports the model when asked: seconds on two busy cores.
    with page.expect_download(timeout=90_000) as download_info:
        button.click()
    download = download_info.value
    assert download.suggested_filename == f"project-{pid}-seaclip-{version_id}.onnx"
    path = tmp_path / "model.onnx"
    download.save_as(str(path))
    saved = page.locator(".toast.ok", has_text="Run it with onnxruntime")
    saved.wait_for()
    shot(page, shots, "66-models-onnx-downloaded")
    model = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    meta = model.get_modelmeta().custom_metadata_map
    assert json.loads(meta["classes"]) == CLASSES and json.loads(meta["kind"]) == "seaclip"
