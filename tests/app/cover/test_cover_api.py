"""The cover report and survey difference through the HTTP API, on both databases."""

from __future__ import annotations

import csv
import datetime as dt
import io
import json
from typing import Any

import pytest
from sqlalchemy import select

from app.images.models import Image, Survey
from app.labels.models import PatchLabel
from app.modelversions.models import ModelVersion
from app.predictions.models import Prediction
from tests.app.conftest import Api, assert_problem


@pytest.fixture
def bay(api: Api) -> dict[str, Any]:
    """Two sites x two surveys of 2 x 2-cell images, predicted; one image per site and
    survey also reviewed (the model called its Ferny cells Background)."""
    owner = api.user("owner@example.org")
    pid = api.project(owner, grid_rows=2, grid_cols=2)["id"]
    with api.app.state.sessionmaker() as session:
        version = ModelVersion(project_id=pid, kind="seafeats", status="active")
        march = Survey(project_id=pid, name="March", date=dt.date(2026, 3, 1))
        sept = Survey(project_id=pid, name="Sept", date=dt.date(2026, 9, 1))
        session.add_all([version, march, sept])
        session.flush()
        n = 0
        for site in ("North", "South"):
            for survey, ferny in ((march, 1), (sept, 3)):
                for i in range(5):
                    n += 1
                    image = Image(
                        project_id=pid,
                        sha256=f"{n:064x}",
                        original_filename=f"{site}-{survey.name}-{i}.jpg",
                        width=40,
                        height=40,
                        size_bytes=1,
                        mime="image/jpeg",
                        site=site,
                        survey_id=survey.id,
                        transect=None,
                    )
                    session.add(image)
                    session.flush()
                    # The truth: `ferny` of the 4 cells are Ferny; the model says Background.
                    true = [1] * ferny + [0] * (4 - ferny)
                    said = [0] * 4 if i % 2 == 0 else true
                    probs = [[[0.9 if k == said[r * 2 + c] else 0.1 / 3 for k in range(4)]
                              for c in range(2)] for r in range(2)]  # fmt: skip
                    session.add(
                        Prediction(
                            image_id=image.id,
                            model_version_id=version.id,
                            rows=2,
                            cols=2,
                            probs=probs,
                            labels=[[0, 0], [0, 0]],
                            uncertainty=0.1,
                            margin=0.8,
                        )
                    )
                    if i < 2:
                        for k in range(4):
                            session.add(PatchLabel(image_id=image.id, row=k // 2, col=k % 2,
                                                   label=true[k]))  # fmt: skip
        session.commit()
    return {"owner": owner, "pid": pid}


def test_cover_report_levels_with_raw_and_corrected(api: Api, bay: dict[str, Any]) -> None:
    owner, pid = bay["owner"], bay["pid"]
    out = api.client.get(f"/api/v1/projects/{pid}/cover", headers=owner)
    assert out.status_code == 200, out.text
    body = out.json()
    assert body["classes"] == ["Background", "Ferny", "Rounded", "Strappy"]
    assert body["correction"]["cells"] == 2 * 2 * 2 * 4
    assert body["correction"]["uncorrected_classes"] == ["Rounded", "Strappy"]
    levels = {(lv["level"], lv["site"], lv["survey"]): lv for lv in body["levels"]}
    north_march = levels[("site_survey", "North", "March")]
    assert north_march["images"] == 5 and north_march["cells"] == 20
    assert north_march["cells_reviewed"] == 8 and north_march["unit"] == "image"
    raw = north_march["raw"]["Ferny"]
    assert raw["low"] is not None and raw["low"] <= raw["mean"] <= raw["high"]
    # Reviewed images are known; predicted ones miss Ferny half of the time.
    assert raw["mean"] < 25.0
    assert north_march["corrected"]["Rounded"] is None
    project = levels[("project", None, None)]
    assert project["images"] == 20
    assert [lv["survey"] for lv in body["levels"] if lv["level"] == "survey"] == ["March", "Sept"]
    only = api.client.get(f"/api/v1/projects/{pid}/cover?levels=image", headers=owner).json()
    assert {lv["level"] for lv in only["levels"]} == {"image"} and len(only["levels"]) == 20


def test_survey_difference_api(api: Api, bay: dict[str, Any]) -> None:
    owner, pid = bay["owner"], bay["pid"]
    url = f"/api/v1/projects/{pid}/cover/difference"
    out = api.client.get(url, params={"site": "North", "first": "March", "second": "Sept"},
                         headers=owner)  # fmt: skip
    assert out.status_code == 200, out.text
    change = out.json()["raw"]["Ferny"]
    assert change["change"] > 0 and change["low"] <= change["change"] <= change["high"]
    missing = api.client.get(url, params={"site": "Nowhere", "first": "March", "second": "Sept"},
                             headers=owner)  # fmt: skip
    assert_problem(missing, 404)
    same = api.client.get(url, params={"site": "North", "first": "March", "second": "March"},
                          headers=owner)  # fmt: skip
    assert_problem(same, 422)
    assert_problem(api.client.get(url, params={"site": "North"}, headers=owner), 422)


def test_cover_refuses_bad_levels_and_strangers(api: Api, bay: dict[str, Any]) -> None:
    owner, pid = bay["owner"], bay["pid"]
    for bad in ("planet", "", "site,,moon"):
        out = api.client.get(f"/api/v1/projects/{pid}/cover", params={"levels": bad},
                             headers=owner)  # fmt: skip
        assert_problem(out, 422)
    stranger = api.user("stranger@example.org")
    assert_problem(api.client.get(f"/api/v1/projects/{pid}/cover", headers=stranger), 404)
    assert_problem(api.client.get(f"/api/v1/projects/{pid}/cover"), 401)
    assert_problem(api.client.get("/api/v1/projects/999999/cover", headers=owner), 404)


def test_project_groups_and_cover_classes_show_in_the_report(api: Api, bay: dict[str, Any]) -> None:
    owner, pid = bay["owner"], bay["pid"]
    url = f"/api/v1/projects/{pid}"
    body = {"cover_classes": True, "class_groups": {"Ferny and Rounded": ["Ferny", "Rounded"]}}
    out = api.client.patch(url, json=body, headers=owner)
    assert out.status_code == 200, out.text
    assert out.json()["cover_classes"] is True
    report = api.client.get(f"{url}/cover?levels=project", headers=owner).json()
    assert report["groups"]["Ferny and Rounded"] == ["Ferny", "Rounded"]
    figure = report["levels"][0]["raw"]["Ferny and Rounded"]
    assert figure["cover_class"] in report["cover_classes"]
    for bad in (
        {"class_groups": {"G": ["Eelgrass"]}},
        {"class_groups": {"Ferny": ["Ferny"]}},
        {"class_groups": {"All seagrass": ["Ferny"]}},
        {"class_groups": {"G": []}},
        {"class_groups": ["Ferny"]},
        {"cover_classes": "yes please"},
    ):
        assert_problem(api.client.patch(url, json=bad, headers=owner), 422)
    cleared = api.client.patch(url, json={"class_groups": None}, headers=owner)
    assert cleared.json()["class_groups"] is None


def test_exports_read_back_with_levels_intervals_and_corrected_cover(
    api: Api, bay: dict[str, Any]
) -> None:
    owner, pid = bay["owner"], bay["pid"]
    with api.app.state.sessionmaker() as session:
        # A site with one image, positioned, in no survey.
        session.add(Image(project_id=pid, sha256="f" * 64, original_filename="lone.jpg",
                          width=40, height=40, size_bytes=1, mime="image/jpeg", site="Lone",
                          latitude=-27.5, longitude=153.2))  # fmt: skip
        session.commit()

    def table(kind: str) -> list[dict[str, str]]:
        out = api.client.get(f"/api/v1/projects/{pid}/exports/{kind}", headers=owner)
        assert out.status_code == 200, out.text
        return list(csv.DictReader(io.StringIO(out.text)))

    sites = {r["site"]: r for r in table("cover-sites")}
    north = sites["North"]
    assert north["level"] == "site" and north["images_labelled"] == "10"
    assert north["interval_unit"] == "image" and north["interval_units"] == "10"
    low, mean, high = (float(north[k]) for k in ("cover_low_pct_Ferny", "cover_pct_Ferny",
                                                  "cover_high_pct_Ferny"))  # fmt: skip
    assert low <= mean <= high
    assert float(north["corrected_pct_Ferny"]) > float(north["cover_pct_Ferny"])
    # Rounded and Strappy have no reviewed cell: neither they nor All seagrass are corrected.
    assert north["corrected_pct_All seagrass"] == "" and north["cover_pct_All seagrass"] != ""
    assert north["corrected_pct_Rounded"] == "" and north["correction_cells"] == "32"
    # One image and no labelled cell: no interval, and it says so.
    assert sites["Lone"]["cover_se_pct_Ferny"] == "" and sites["Lone"]["interval_note"]
    surveys = table("cover-surveys")
    # March, Sept, and the images in no survey (the lone one), last.
    assert [r["survey"] for r in surveys if r["level"] == "survey"] == ["March", "Sept", ""]
    pair = next(r for r in surveys if r["level"] == "site_survey" and r["site"] == "South")
    assert pair["survey"] == "March" and pair["survey_date"] == "2026-03-01"
    assert pair["images"] == "5" and pair["cover_se_pct_Ferny"] != ""
    images = {r["image"]: r for r in table("cover-images")}
    first = images["North-March-0.jpg"]
    assert first["level"] == "image" and first["survey"] == "March"
    assert first["corrected_pct_Ferny"] != "" and first["interval_note"]
    assert {r["level"] for r in table("cover-levels")} == {
        "project", "survey", "site", "site_survey"
    }  # fmt: skip
    out = api.client.get(f"/api/v1/projects/{pid}/exports/geojson", headers=owner)
    collection = json.loads(out.text)
    assert collection["correction_cells"] == 32
    (lone,) = collection["features"]
    assert lone["properties"]["level"] == "image" and lone["properties"]["survey"] is None


def test_a_scale_of_the_projects_own_names_every_class(api: Api, bay: dict[str, Any]) -> None:
    """Custom cover-class edges: kept, read back, and used by the report, its CSVs and
    the GeoJSON; bad edges are refused saying what is wrong, strangers are not told."""
    owner, pid = bay["owner"], bay["pid"]
    url = f"/api/v1/projects/{pid}"
    own = [0, 10, 30, 70, 100]
    names = ["0-10", "10-30", "30-70", "70-100"]
    out = api.client.patch(url, json={"cover_classes": True, "cover_class_bounds": own},
                           headers=owner)  # fmt: skip
    assert out.status_code == 200, out.text
    assert out.json()["cover_class_bounds"] == own
    assert api.client.get(url, headers=owner).json()["cover_class_bounds"] == own
    report = api.client.get(f"{url}/cover?levels=project,site", headers=owner).json()
    assert report["cover_classes"] == names
    assert report["cover_scale"] == "the project's own scale (0-10, 10-30, 30-70, 70-100 %)"
    figures = [f for level in report["levels"] for f in level["raw"].values() if f]
    assert figures and all(f["cover_class"] in names for f in figures)
    ferny = report["levels"][0]["raw"]["Ferny"]  # 30.0 % as shown: the edge is in 10-30
    assert ferny["mean"] == 30.0 and ferny["cover_class"] == "10-30"

    def rows(kind: str) -> list[dict[str, str]]:
        text = api.client.get(f"{url}/exports/{kind}", headers=owner).text
        return list(csv.DictReader(io.StringIO(text)))

    for kind in ("cover-sites", "cover-images", "cover-surveys"):
        got = {r[k] for r in rows(kind) for k in r if k.startswith("cover_class_") and r[k]}
        assert got and got <= set(names), (kind, got)
    with api.app.state.sessionmaker() as session:
        placed = session.scalars(select(Image).where(Image.project_id == pid)).first()
        assert placed is not None
        placed.latitude, placed.longitude = -27.5, 153.2
        session.commit()
    collection = json.loads(api.client.get(f"{url}/exports/geojson", headers=owner).text)
    (feature,) = collection["features"]
    shown = feature["properties"]
    assert shown["cover_class_Ferny"] in names and shown["corrected_class_Ferny"] in names
    assert shown["cover_class_All seagrass"] in names
    # Back to the default scale: stored as none, named as the default.
    reset = api.client.patch(url, json={"cover_class_bounds": [0, 5, 25, 50, 75, 100]},
                             headers=owner)  # fmt: skip
    assert reset.json()["cover_class_bounds"] is None
    report = api.client.get(f"{url}/cover?levels=project", headers=owner).json()
    default = "the Braun-Blanquet scale (0-5, 5-25, 25-50, 50-75, 75-100 %"
    assert report["cover_scale"].startswith(default)
    for bad, words in (
        ([5, 50, 100], "the first edge must be 0 %, not 5"),
        ([0, 50, 90], "the last edge must be 100 %, not 90"),
        ([0, 50, 50, 100], "the edge 50 comes twice"),
        ([0, 60, 40, 100], "the edges must increase: 40 comes after 60"),
        (list(range(0, 101, 5)), "a scale has 2 to 10 classes"),
        ([0, "ten", 100], "edge 2 ('ten') is not a number"),
        ("0, 10, 100", "as a list of percentages"),
    ):
        body = assert_problem(api.client.patch(url, json={"cover_class_bounds": bad},
                                               headers=owner), 422)  # fmt: skip
        assert "cover_class_bounds" in body["detail"] and words in body["detail"], body
    nan = api.client.patch(url, content='{"cover_class_bounds": [0, NaN, 100]}',
                           headers={**owner, "content-type": "application/json"})  # fmt: skip
    assert "is not a number" in assert_problem(nan, 422)["detail"]
    assert api.client.get(url, headers=owner).json()["cover_class_bounds"] is None
    stranger = api.user("stranger@example.org")
    assert_problem(api.client.patch(url, json={"cover_class_bounds": own}, headers=stranger), 404)
    viewer = api.user("viewer@example.org")
    api.add_member(owner, pid, "viewer@example.org", "viewer")
    assert_problem(api.client.patch(url, json={"cover_class_bounds": own}, headers=viewer), 403)
