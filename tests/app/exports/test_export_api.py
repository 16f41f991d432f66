"""Export downloads through the HTTP API, on SQLite and PostgreSQL."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import Any

import pytest
from PIL import Image as PILImage
from pycocotools.coco import COCO

from app.modelversions.models import ModelVersion
from app.predictions.models import Prediction
from tests.app.conftest import Api, assert_problem


def _jpeg(colour: tuple[int, int, int], size: tuple[int, int] = (80, 50)) -> bytes:
    out = io.BytesIO()
    PILImage.new("RGB", size, colour).save(out, format="JPEG")
    return out.getvalue()


def _csv(response: Any) -> list[dict[str, str]]:
    return list(csv.DictReader(io.StringIO(response.text)))


@pytest.fixture
def survey(api: Api) -> dict[str, Any]:
    """A 2 x 2 project with three images: tagged, partly reviewed, predicted."""
    owner = api.user("owner@example.org")
    project = api.project(owner, grid_rows=2, grid_cols=2)
    pid = project["id"]
    metadata = (
        "filename,site,latitude,longitude\n"
        "a.jpg,North,-27.5,153.25\n"
        "b.jpg,North,,\n"
        "c.jpg,South,-27.6,153.3\n"
    )
    files = [
        ("files", ("a.jpg", _jpeg((200, 10, 10)), "image/jpeg")),
        ("files", ("b.jpg", _jpeg((10, 200, 10)), "image/jpeg")),
        ("files", ("c.jpg", _jpeg((10, 10, 200), (81, 51)), "image/jpeg")),
        ("metadata", ("meta.csv", metadata.encode(), "text/csv")),
    ]
    response = api.client.post(f"/api/v1/projects/{pid}/images", files=files, headers=owner)
    assert response.status_code == 200, response.text
    ids = {f["filename"]: f["image_id"] for f in response.json()["files"]}
    assert len(ids) == 3 and all(ids.values())
    a, b, c = ids["a.jpg"], ids["b.jpg"], ids["c.jpg"]
    for image_id, label in ((a, "Strappy"), (b, "Ferny")):
        r = api.client.put(f"/api/v1/images/{image_id}/label", json={"label": label},
                           headers=owner)  # fmt: skip
        assert r.status_code == 200, r.text
    r = api.client.put(
        f"/api/v1/images/{a}/cells",
        json={"base_version": 0, "cells": [{"row": 0, "col": 0, "label": "Rounded"},
                                           {"row": 1, "col": 1, "label": "Background"}]},
        headers=owner,
    )  # fmt: skip
    assert r.status_code == 200, r.text
    # Predictions come from the workers; write them as a worker would.
    with api.app.state.sessionmaker() as session:
        old = ModelVersion(project_id=pid, kind="seaclip", status="retired")
        active = ModelVersion(project_id=pid, kind="seafeats", status="active")
        session.add_all([old, active])
        session.flush()

        def prediction(image_id: int, version: ModelVersion, label: int) -> Prediction:
            probs = [[[0.9 if k == label else 0.1 / 3 for k in range(4)] for _ in range(2)]
                     for _ in range(2)]  # fmt: skip
            return Prediction(image_id=image_id, model_version_id=version.id, rows=2, cols=2,
                              probs=probs, labels=[[label] * 2] * 2, uncertainty=0.2,
                              margin=0.8)  # fmt: skip

        # a: active says Strappy (3), retired says Ferny; c: only the retired one.
        session.add_all([prediction(a, active, 3), prediction(a, old, 1),
                         prediction(c, old, 1)])  # fmt: skip
        session.commit()
        versions = {"active": f"seafeats-{active.id}", "old": f"seaclip-{old.id}"}
    return {"api": api, "owner": owner, "pid": pid, "a": a, "b": b, "c": c, **versions}


def _get(survey: dict[str, Any], kind: str) -> Any:
    api: Api = survey["api"]
    response = api.client.get(
        f"/api/v1/projects/{survey['pid']}/exports/{kind}", headers=survey["owner"]
    )
    assert response.status_code == 200, response.text
    return response


def test_cells_export(survey: dict[str, Any]) -> None:
    response = _get(survey, "cells")
    assert response.headers["content-type"].startswith("text/csv")
    assert response.headers["content-disposition"] == (
        f'attachment; filename="project-{survey["pid"]}-cells.csv"'
    )
    rows = _csv(response)
    assert len(rows) == 12
    by_image: dict[int, list[dict[str, str]]] = {}
    for row in rows:
        by_image.setdefault(int(row["image_id"]), []).append(row)
    a = by_image[survey["a"]]
    assert [(r["label"], r["source"]) for r in a] == [
        ("Rounded", "human"), ("Strappy", "model"), ("Strappy", "model"), ("Background", "human"),
    ]  # fmt: skip
    assert a[1]["model_version"] == survey["active"]  # the active version wins
    assert float(a[1]["prob_Strappy"]) == pytest.approx(0.9)
    assert (a[3]["x_px"], a[3]["y_px"], a[3]["w_px"], a[3]["h_px"]) == ("40", "25", "40", "25")
    c = by_image[survey["c"]]
    assert {r["label"] for r in c} == {"Ferny"}  # latest (only) prediction
    assert {r["model_version"] for r in c} == {survey["old"]}
    assert all(r["label"] == "" for r in by_image[survey["b"]])


def test_image_labels_and_cover_exports(survey: dict[str, Any]) -> None:
    labels = {r["image"]: r for r in _csv(_get(survey, "image-labels"))}
    assert labels["a.jpg"]["label"] == "Strappy" and labels["a.jpg"]["site"] == "North"
    assert labels["c.jpg"]["label"] == ""
    cover = {r["image"]: r for r in _csv(_get(survey, "cover-images"))}
    a = cover["a.jpg"]
    assert a["source"] == "reviewed+prediction" and a["cells_reviewed"] == "2"
    assert (float(a["cover_pct_Rounded"]), float(a["cover_pct_Strappy"])) == (25.0, 50.0)
    assert cover["b.jpg"]["source"] == "none"
    assert cover["c.jpg"]["source"] == "prediction"
    assert float(cover["c.jpg"]["cover_pct_Ferny"]) == 100.0
    sites = {r["site"]: r for r in _csv(_get(survey, "cover-sites"))}
    assert set(sites) == {"North", "South"}
    north = sites["North"]
    assert (north["images"], north["images_labelled"]) == ("2", "1")
    assert float(north["cover_pct_Strappy"]) == 50.0
    assert float(sites["South"]["cover_pct_Ferny"]) == 100.0


def test_coco_coralnet_and_geojson_exports(survey: dict[str, Any], tmp_path: Path) -> None:
    path = tmp_path / "coco.json"
    path.write_bytes(_get(survey, "coco").content)
    coco = COCO(str(path))
    assert [c["name"] for c in coco.loadCats(coco.getCatIds())] == [
        "Background", "Ferny", "Rounded", "Strappy",
    ]  # fmt: skip
    assert len(coco.getImgIds()) == 3
    assert len(coco.getAnnIds()) == 8  # a: 4 cells, b: none, c: 4 cells
    rounded = coco.getCatIds(catNms=["Rounded"])
    (ann,) = coco.loadAnns(coco.getAnnIds(imgIds=[survey["a"]], catIds=rounded))
    assert ann["bbox"] == [0, 0, 40, 25] and coco.annToMask(ann).sum() == 40 * 25

    points = _csv(_get(survey, "coralnet"))
    assert {"Name", "Row", "Column", "Label"} == set(points[0])
    assert ("a.jpg", "12", "20", "Rounded") in [
        (p["Name"], p["Row"], p["Column"], p["Label"]) for p in points
    ]

    response = _get(survey, "geojson")
    assert response.headers["content-type"].startswith("application/geo+json")
    data = json.loads(response.content)
    features = {f["properties"]["image"]: f for f in data["features"]}
    assert set(features) == {"a.jpg", "c.jpg"}  # b has no coordinates
    assert features["a.jpg"]["geometry"]["coordinates"] == [153.25, -27.5]
    assert features["c.jpg"]["properties"]["cover_pct_Ferny"] == 100.0


def test_empty_project_exports_every_kind(api: Api) -> None:
    owner = api.user("empty@example.org")
    pid = api.project(owner)["id"]
    for kind in ("cells", "image-labels", "cover-images", "cover-sites", "coralnet"):
        response = api.client.get(f"/api/v1/projects/{pid}/exports/{kind}", headers=owner)
        assert response.status_code == 200
        assert len(response.text.strip().splitlines()) == 1  # the header only
    for kind in ("coco", "geojson"):
        response = api.client.get(f"/api/v1/projects/{pid}/exports/{kind}", headers=owner)
        assert response.status_code == 200 and json.loads(response.content)


def test_export_access_and_bad_kinds(api: Api) -> None:
    owner = api.user("owner2@example.org")
    stranger = api.user("stranger@example.org")
    api.user("viewer@example.org")
    pid = api.project(owner)["id"]
    url = f"/api/v1/projects/{pid}/exports/cells"
    assert_problem(api.client.get(url), 401)
    assert_problem(api.client.get(url, headers=stranger), 404)
    assert_problem(api.client.get("/api/v1/projects/99999/exports/cells", headers=owner), 404)
    api.add_member(owner, pid, "viewer@example.org", "viewer")
    viewer_headers = api.user("viewer2@example.org")
    api.add_member(owner, pid, "viewer2@example.org", "viewer")
    assert api.client.get(url, headers=viewer_headers).status_code == 200
    for bad in ("shapefile", "cells';DROP TABLE images;--", "cells%00"):
        assert_problem(api.client.get(f"/api/v1/projects/{pid}/exports/{bad}", headers=owner), 422)
    # A traversal attempt never reaches the export route at all.
    response = api.client.get(f"/api/v1/projects/{pid}/exports/..%2F..%2Fetc", headers=owner)
    assert response.status_code in (404, 422)


def test_route_kinds_match_the_formats() -> None:
    from app.exports.registry import EXPORTS
    from app.exports.views import ExportKind

    assert {kind.value for kind in ExportKind} == set(EXPORTS)
