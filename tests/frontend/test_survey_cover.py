"""The survey-structured cover report in a real browser: each site's trend across its
surveys with 95 % intervals (raw and corrected), the difference test between two
surveys, the table of every site and survey with its sample size; axe finds no serious
violation and nothing scrolls sideways at phone width. Screenshots at 1440x900 and
390x844."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import pytest
from PIL import Image as PILImage
from sqlalchemy.orm import Session

from app.db import create_db_engine
from app.labels.models import PatchLabel
from app.models import load_all_models
from app.modelversions.models import ModelVersion
from app.predictions.models import Prediction
from tests.frontend.conftest import sign_in
from tests.frontend.server import EMAIL, PASSWORD, Service
from tests.frontend.test_survey_loop import api
from tests.frontend.test_uploads_reports import (
    DESKTOP,
    PHONE,
    assert_fits,
    axe_violations,
    require_axe,
)

pytestmark = [pytest.mark.browser, pytest.mark.timeout(300)]

SITES = ("North bank", "Channel")
SURVEYS = (("2026-03-14", 1), ("2026-09-02", 3))  # (survey, Ferny cells of 4)
PER_LEVEL = 4


def _photo(n: int) -> bytes:
    out = io.BytesIO()
    PILImage.new("RGB", (40, 40), (n * 13 % 256, n * 29 % 256, 120)).save(out, format="PNG")
    return out.getvalue()


def _seed(page: Any, service: Service) -> int:
    body = {"name": "Moreton Bay resurvey", "grid_rows": 2, "grid_cols": 2}
    pid = api(page, service, "POST", "/projects", data=body)["id"]
    placed: list[tuple[int, int]] = []  # (image id, Ferny cells)
    n = 0
    for site in SITES:
        for survey, ferny in SURVEYS:
            ids = []
            for i in range(PER_LEVEL):
                n += 1
                photo = {"name": f"{site[:2]}-{survey}-{i}.png", "mimeType": "image/png",
                         "buffer": _photo(n)}  # fmt: skip
                out = api(page, service, "POST", f"/projects/{pid}/images",
                          multipart={"files": photo})  # fmt: skip
                ids.append(out["files"][0]["image_id"])
            body = {"image_ids": ids, "site": site, "survey": survey, "transect": "T1"}
            api(page, service, "PATCH", f"/projects/{pid}/images", data=body)
            placed += [(i, ferny) for i in ids]
    # Predictions come from the workers; written as one would, by a model that calls
    # every other image's Ferny cells Background. The first image of each site and survey
    # is reviewed.
    load_all_models()  # every table the rows' foreign keys name
    engine = create_db_engine(f"sqlite:///{service.root / 'seagrass.db'}")
    with Session(engine) as session:
        version = ModelVersion(project_id=pid, kind="seafeats", status="active")
        session.add(version)
        session.flush()
        for k, (image_id, ferny) in enumerate(placed):
            true = [1] * ferny + [0] * (4 - ferny)
            said = [0] * 4 if k % 2 else true
            probs = [[[0.85 if c == said[r * 2 + col] else 0.05 for c in range(4)]
                      for col in range(2)] for r in range(2)]  # fmt: skip
            session.add(Prediction(image_id=image_id, model_version_id=version.id, rows=2, cols=2,
                                   probs=probs, labels=[[0, 0], [0, 0]], uncertainty=0.2,
                                   margin=0.7))  # fmt: skip
            if k % PER_LEVEL == 0:
                session.add_all(PatchLabel(image_id=image_id, row=c // 2, col=c % 2,
                                           label=true[c]) for c in range(4))  # fmt: skip
        session.commit()
    engine.dispose()
    return pid


def desktop_page(browser: Any, service: Service) -> tuple[Any, Any]:
    """A desktop-sized context of its own and its page, signed in as the tests' admin."""
    ctx = browser.new_context(viewport=DESKTOP, device_scale_factor=1, bypass_csp=True)
    page = ctx.new_page()
    page.set_default_timeout(20_000)
    sign_in(page, service, EMAIL, PASSWORD)
    return ctx, page


def test_trend_and_survey_table(browser: Any, service: Service, shots: Path) -> None:
    ctx, page = desktop_page(browser, service)
    pid = _seed(page, service)
    page.goto(f"{service.url}/#/p/{pid}/cover")
    page.wait_for_selector("#trend-chart")
    assert "reviewed cells" in page.inner_text("#cover-correction")
    # Two surveys of North bank, each with its sample size under it.
    chart = page.locator("#trend-chart")
    assert chart.locator("text").filter(has_text="n = 4").count() == 2
    rows = page.locator("#survey-table tbody tr")
    assert rows.count() == len(SITES) * len(SURVEYS)
    assert "(" in rows.first.inner_text() and "4" in rows.first.inner_text()
    page.select_option("#trend-which", "corrected")
    page.wait_for_selector("#trend-chart")
    page.click("#diff-run")
    page.wait_for_function(
        "() => document.querySelector('#trend-difference').textContent.length > 0"
    )
    text = page.inner_text("#trend-difference")
    assert "percentage points" in text and "interval" in text, text
    page.locator("#survey-cover").screenshot(path=str(shots / "survey-cover-desktop.png"))
    page.screenshot(path=str(shots / "cover-report-desktop.png"), full_page=True)
    require_axe()
    found = axe_violations(page)
    assert not found, found
    phone = browser.new_context(viewport=PHONE, device_scale_factor=1, bypass_csp=True,
                                storage_state=ctx.storage_state(), is_mobile=True,
                                has_touch=True)  # fmt: skip
    small = phone.new_page()
    small.goto(f"{service.url}/#/p/{pid}/cover")
    small.wait_for_selector("#trend-chart")
    small.wait_for_timeout(300)
    assert_fits(small)
    width = small.evaluate("document.querySelector('#trend-chart').getBoundingClientRect().width")
    assert width <= PHONE["width"]
    small.locator("#survey-cover").screenshot(path=str(shots / "survey-cover-phone.png"))
    assert not axe_violations(small)
    phone.close()
    ctx.close()
