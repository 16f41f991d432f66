"""The optional Unclassified cell label: a project setting; such cells are kept out of
training data, scoring and cover, and cover reports their share. Also who saved a
version (the review screen tells your other tab from another reviewer)."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import Any

from app.flows.evaluation import reviewed_cells_outside
from app.flows.training_data import build_training_folder
from app.projects.models import Project
from tests.app.conftest import Api, assert_problem
from tests.app.helpers import jpeg_bytes


def _image(api: Api, headers: dict[str, str], pid: int) -> int:
    files = [("files", ("a.jpg", jpeg_bytes(160, 100), "image/jpeg"))]
    out = api.client.post(f"/api/v1/projects/{pid}/images", files=files, headers=headers)
    assert out.status_code == 200, out.text
    image_id: int = out.json()["files"][0]["image_id"]
    return image_id


def _write(api: Api, headers: dict[str, str], image_id: int, cells: list[dict[str, Any]]) -> Any:
    base = api.client.get(f"/api/v1/images/{image_id}/cells", headers=headers).json()["version"]
    return api.client.put(
        f"/api/v1/images/{image_id}/cells",
        json={"base_version": base, "cells": cells},
        headers=headers,
    )


def _csv(api: Api, headers: dict[str, str], pid: int, kind: str) -> list[dict[str, str]]:
    out = api.client.get(f"/api/v1/projects/{pid}/exports/{kind}", headers=headers)
    assert out.status_code == 200, out.text
    return list(csv.DictReader(io.StringIO(out.text)))


def test_unclassified_is_a_project_setting(api: Api) -> None:
    ann = api.user("ann@example.org")
    project = api.project(ann)
    assert project["unclassified_cells"] is False
    pid = project["id"]
    image_id = _image(api, ann, pid)
    body = assert_problem(_write(api, ann, image_id, [{"row": 0, "col": 0, "label": -1}]), 422)
    assert "Unclassified" in body["detail"]
    assert_problem(_write(api, ann, image_id, [{"row": 0, "col": 0, "label": "unclassified"}]), 422)

    on = api.client.patch(f"/api/v1/projects/{pid}", json={"unclassified_cells": True}, headers=ann)
    assert on.status_code == 200 and on.json()["unclassified_cells"] is True
    out = _write(
        api,
        ann,
        image_id,
        [{"row": 0, "col": 0, "label": -1}, {"row": 0, "col": 1, "label": "Unclassified"}],
    )
    assert out.status_code == 200, out.text
    assert sorted(c["label"] for c in out.json()["cells"]) == [-1, -1]
    # Image tags stay classes: an image is never "unclassified".
    tag = api.client.put(f"/api/v1/images/{image_id}/label", json={"label": -1}, headers=ann)
    assert_problem(tag, 422)
    # Turning it off would orphan those cells.
    off = api.client.patch(
        f"/api/v1/projects/{pid}", json={"unclassified_cells": False}, headers=ann
    )
    assert_problem(off, 409)
    # A class of that name would be ambiguous.
    classes = [*project["classes"], {"name": "unclassified", "colour": "#123456"}]
    clash = api.client.patch(f"/api/v1/projects/{pid}", json={"classes": classes}, headers=ann)
    assert_problem(clash, 422)
    fresh = api.client.post(
        "/api/v1/projects",
        json={"name": "x", "classes": classes, "unclassified_cells": True},
        headers=ann,
    )
    assert_problem(fresh, 422)


def test_unclassified_cells_are_left_out_of_cover_training_and_scoring(
    api: Api, tmp_path: Path
) -> None:
    ann = api.user("ann@example.org")
    pid = api.project(ann, grid_rows=2, grid_cols=2, unclassified_cells=True)["id"]
    image_id = _image(api, ann, pid)
    assert api.client.put(
        f"/api/v1/images/{image_id}/label", json={"label": "Strappy"}, headers=ann
    ).is_success
    cells = [
        {"row": 0, "col": 0, "label": "Strappy"},
        {"row": 0, "col": 1, "label": "Strappy"},
        {"row": 1, "col": 0, "label": "Ferny"},
        {"row": 1, "col": 1, "label": "Unclassified"},
    ]
    assert _write(api, ann, image_id, cells).status_code == 200

    # Cover: 3 classified cells (2 Strappy, 1 Ferny); the hidden one is a 25 % share.
    (row,) = _csv(api, ann, pid, "cover-images")
    assert float(row["cover_pct_Strappy"]) == round(200 / 3, 4)
    assert round(float(row["cover_pct_Ferny"]), 4) == round(100 / 3, 4)
    assert float(row["cover_pct_Background"]) == 0
    assert row["cells_unclassified"] == "1"
    assert float(row["unclassified_pct"]) == 25.0
    (site,) = _csv(api, ann, pid, "cover-sites")
    assert float(site["unclassified_pct"]) == 25.0
    # The cells table names it; COCO and CoralNet leave it out.
    labels = {(r["row"], r["col"]): r["label"] for r in _csv(api, ann, pid, "cells")}
    assert labels[("1", "1")] == "Unclassified"
    coco = json.loads(api.client.get(f"/api/v1/projects/{pid}/exports/coco", headers=ann).text)
    assert len(coco["annotations"]) == 3
    assert len(_csv(api, ann, pid, "coralnet")) == 3

    with api.app.state.sessionmaker() as session:
        project = session.get(Project, pid)
        assert project is not None
        folder = build_training_folder(
            session, api.app.state.storage, project, tmp_path / "train" / "images"
        )
        assert folder.cells_csv is not None
        trained = list(csv.DictReader(folder.cells_csv.open()))
        assert len(trained) == 3
        assert all(r["label"] in ("Strappy", "Ferny") for r in trained)
        assert all(label >= 0 for _, _, _, label in folder.snapshot["cells"])
        truth = reviewed_cells_outside(session, pid, set())
        assert truth == {image_id: {(0, 0): 3, (0, 1): 3, (1, 0): 1}}


def test_cells_say_who_saved_the_current_version(api: Api) -> None:
    ann = api.user("ann@example.org")
    bob = api.user("bob@example.org")
    pid = api.project(ann)["id"]
    api.add_member(ann, pid, "bob@example.org", "annotator")
    image_id = _image(api, ann, pid)
    state = api.client.get(f"/api/v1/images/{image_id}/cells", headers=ann).json()
    assert state["saved_by"] is None
    assert (
        _write(api, ann, image_id, [{"row": 0, "col": 0, "label": 1}]).json()["saved_by"]
        == (api.users["ann@example.org"])
    )
    assert _write(api, bob, image_id, [{"row": 0, "col": 1, "label": 2}]).status_code == 200
    stale = api.client.put(
        f"/api/v1/images/{image_id}/cells",
        json={"base_version": 1, "cells": [{"row": 0, "col": 2, "label": 3}]},
        headers=ann,
    )
    body = assert_problem(stale, 409)
    assert body["current"]["saved_by"] == api.users["bob@example.org"]
