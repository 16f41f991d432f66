"""Point annotations as cell labels, on both databases: a CoralNet export round-trips
into a new project, every kind of bad row is reported by line while the good rows are
stored, and files that cannot be read store nothing at all."""

from __future__ import annotations

import csv
import io
import json
import random
import time
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import func, select

from app.auth.models import Membership
from app.flows.training_data import build_training_folder
from app.imports import point_views
from app.imports import points as points_module
from app.imports.models import PointCodeMapping, PointImport
from app.labels.models import LabelEvent, PatchLabel
from app.projects.models import Project
from ml.labels import read_cell_label_rows
from tests.app.conftest import Api, JobsEnv, assert_problem
from tests.app.helpers import multipart, multipart_headers
from tests.support.factories import CLASSES, COLS, ROWS, make_project

WIDTH, HEIGHT = COLS * 32, ROWS * 32  # the factory's images: 96 x 64, cells of 32 px


def _post(
    api: Api,
    headers: dict[str, str],
    pid: int,
    data: bytes,
    mapping: dict[str, Any] | None = None,
    *,
    preview: bool = False,
    name: str = "points.csv",
    **query: Any,
) -> Any:
    parts: list[tuple[str, bytes | str, bytes]] = [("file", name, data)]
    if mapping is not None:
        parts.append(("mapping", "mapping.json", json.dumps(mapping).encode()))
    url = f"/api/v1/projects/{pid}/point-imports" + ("/preview" if preview else "")
    return api.client.post(
        url, content=multipart(parts), headers=multipart_headers(headers), params=query
    )


def _cells(api: Api, image_ids: list[int]) -> dict[int, dict[tuple[int, int], tuple[int, str]]]:
    with api.app.state.sessionmaker() as session:
        rows = session.scalars(select(PatchLabel).where(PatchLabel.image_id.in_(image_ids)))
        out: dict[int, dict[tuple[int, int], tuple[int, str]]] = {}
        for cell in rows:
            out.setdefault(cell.image_id, {})[(cell.row, cell.col)] = (cell.label, cell.source)
        return out


def _count(api: Api, model: Any) -> int:
    with api.app.state.sessionmaker() as session:
        return int(session.scalar(select(func.count()).select_from(model)) or 0)


def _second_project(env: JobsEnv, tmp_path: Path, name: str = "Copy") -> Any:
    """The same photos (same names) in a new project of the owner, with no cells."""
    with env.api.app.state.sessionmaker() as session:
        copy = make_project(session, env.api.app.state.storage, tmp_path, images=4, name=name)
        session.add(
            Membership(
                project_id=copy.project_id,
                user_id=env.api.users["owner@example.org"],
                role="admin",
            )
        )
        session.commit()
    return copy


def test_coralnet_export_round_trips_into_a_new_project(jobs_env: JobsEnv, tmp_path: Path) -> None:
    api, owner = jobs_env.api, jobs_env.owner
    source = jobs_env.survey
    # Every cell of the source reviewed, as a finished CoralNet-style project would be.
    with api.app.state.sessionmaker() as session:
        for image_id, truth in source.truth.items():
            for (row, col), label in truth.items():
                session.add(PatchLabel(image_id=image_id, row=row, col=col, label=label))
        session.commit()
    export = api.client.get(f"/api/v1/projects/{source.project_id}/exports/coralnet", headers=owner)
    assert export.status_code == 200
    assert export.text.splitlines()[0] == "Name,Row,Column,Label"

    copy = _second_project(jobs_env, tmp_path / "copy")
    preview = _post(api, owner, copy.project_id, export.content, preview=True)
    assert preview.status_code == 200, preview.text
    body = preview.json()
    assert body["format"] == "coralnet" and body["coordinates"] == "pixel"
    assert body["points"] == len(source.image_ids) * ROWS * COLS and body["problems_total"] == 0
    # The export writes class names, so each code maps to its class of the same name.
    assert {c["code"]: c["label_name"] for c in body["codes"]} == {
        c["code"]: c["code"] for c in body["codes"]
    }
    assert _count(api, PointImport) == 0  # a preview stores nothing

    mapping = {c["code"]: c["label_name"] for c in body["codes"]}
    result = _post(api, owner, copy.project_id, export.content, mapping)
    assert result.status_code == 200, result.text
    report = result.json()
    assert report["cells_stored"] == len(source.image_ids) * ROWS * COLS
    assert report["conflicts_total"] == report["ties_total"] == report["problems_total"] == 0
    imported = _cells(api, copy.image_ids)
    for source_id, copy_id in zip(source.image_ids, copy.image_ids, strict=True):
        assert {k: v[0] for k, v in imported[copy_id].items()} == source.truth[source_id]
        assert {v[1] for v in imported[copy_id].values()} == {"human"}
    # Each cell records its import; the cells count as reviewed and go into training.
    state = api.client.get(f"/api/v1/images/{copy.image_ids[0]}/cells", headers=owner).json()
    assert state["version"] == 1
    assert {c["point_import_id"] for c in state["cells"]} == {report["import_id"]}
    with api.app.state.sessionmaker() as session:
        project = session.get(Project, copy.project_id)
        assert project is not None
        folder = build_training_folder(session, api.app.state.storage, project, tmp_path / "train")
        assert folder.cells_csv is not None
        assert len(read_cell_label_rows(folder.cells_csv)) == len(copy.image_ids) * ROWS * COLS
        events = session.scalar(select(func.count()).select_from(LabelEvent).where(
            LabelEvent.image_id.in_(copy.image_ids), LabelEvent.row.is_not(None)))  # fmt: skip
        assert events == len(copy.image_ids) * ROWS * COLS

    # Importing the same file again changes nothing; a reviewer's edit ends the import's
    # claim on that cell.
    again = _post(api, owner, copy.project_id, export.content, mapping).json()
    assert again["cells_stored"] == 0 and again["cells_unchanged"] == report["cells_stored"]
    put = api.client.put(
        f"/api/v1/images/{copy.image_ids[0]}/cells",
        json={"base_version": 1, "cells": [{"row": 0, "col": 0, "label": "Strappy"}]},
        headers=owner,
    )
    assert put.status_code == 200, put.text
    edited = {(c["row"], c["col"]): c for c in put.json()["cells"]}
    assert edited[(0, 0)]["point_import_id"] is None
    assert edited[(0, 1)]["point_import_id"] == report["import_id"]


def test_mapping_of_coralnet_codes_is_remembered_per_project(
    jobs_env: JobsEnv, tmp_path: Path
) -> None:
    api, owner = jobs_env.api, jobs_env.owner
    pid = jobs_env.survey.project_id
    first = jobs_env.survey.image_ids[0]
    with api.app.state.sessionmaker() as session:
        name = session.get(Project, pid)
        assert name is not None
    image_name = _image_name(api, first)
    rows = [
        "Name,Date,Aux1,Row,Column,Label,Annotator",
        f"{image_name},2024-01-02,Site A,10,10,Sand,diver",
        f"{image_name},2024-01-02,Site A,10,40,SG_Strap,diver",
        f"{image_name},2024-01-02,Site A,10,70,Off,diver",
        f"{image_name},2024-01-02,Site A,40,10,SG_Strap,diver",
    ]
    data = ("\n".join(rows) + "\n").encode()
    body = _post(api, owner, pid, data, preview=True).json()
    assert body["ignored_columns"] == ["Date", "Aux1", "Annotator"]
    codes = {c["code"]: c for c in body["codes"]}
    assert {k: (v["points"], v["label_name"], v["remembered"]) for k, v in codes.items()} == {
        "SG_Strap": (2, "skip", False), "Sand": (1, "skip", False), "Off": (1, "skip", False),
    }  # fmt: skip
    mapping = {"Sand": "Background", "SG_Strap": "Strappy", "Off": None}
    result = _post(api, owner, pid, data, mapping).json()
    assert result["cells_stored"] == 3 and result["points_skipped"] == 1
    assert {(c[0]) for c in _cells(api, [first])[first].values()} == {0, 3}
    # The next preview offers the same choices, marked as remembered.
    again = {c["code"]: c for c in _post(api, owner, pid, data, preview=True).json()["codes"]}
    assert {k: (v["label_name"], v["remembered"]) for k, v in again.items()} == {
        "SG_Strap": ("Strappy", True), "Sand": ("Background", True), "Off": ("skip", True),
    }  # fmt: skip
    # Remembered per project: another project starts from nothing.
    other = _second_project(jobs_env, tmp_path / "other")
    fresh = _post(api, owner, other.project_id, data, preview=True).json()
    assert fresh["points"] == 0 or not any(c["remembered"] for c in fresh["codes"])


def _image_name(api: Api, image_id: int) -> str:
    from app.images.models import Image

    with api.app.state.sessionmaker() as session:
        image = session.get(Image, image_id)
        assert image is not None
        return image.original_filename


def test_bad_rows_are_reported_by_line_and_only_good_rows_stored(jobs_env: JobsEnv) -> None:
    api, owner = jobs_env.api, jobs_env.owner
    pid = jobs_env.survey.project_id
    ids = jobs_env.survey.image_ids
    a, b = _image_name(api, ids[0]), _image_name(api, ids[1])
    lines = [
        "image,x,y,label",
        f"{a},5,5,Ferny",  # 2: good, cell (0, 0)
        f"{a},70,40,Rounded",  # 3: good, cell (1, 2)
        "nope.png,5,5,Ferny",  # 4: unknown image
        f"{a},200,5,Ferny",  # 5: outside the image
        f"{a},-1,5,Ferny",  # 6: outside the image
        f"{a},abc,5,Ferny",  # 7: not a number
        f"{a},5,6,",  # 8: no label
        f"{a},5,7,Kelp",  # 9: code the mapping does not name
        f"{a},5,5,Ferny",  # 10: duplicate of line 2
        f"{a},70,40,Strappy",  # 11: same point as line 3, another label
        f"{b},40,5,Ferny",  # 12-14: cell (0, 1) of b: 2 Ferny vs 1 Strappy, a conflict
        f"{b},41,5,Ferny",
        f"{b},42,5,Strappy",
        f"{b},40,40,Ferny",  # 15-16: cell (1, 1) of b: 1 vs 1, a tie
        f"{b},41,40,Rounded",
        f"{b},80,40,Fish",  # 17: mapped to skip
        ",5,5,Ferny",  # 18: no image name
    ]
    data = ("\n".join(lines) + "\n").encode()
    mapping = {"Ferny": "Ferny", "Rounded": "Rounded", "Strappy": "Strappy", "Fish": "skip"}
    response = _post(api, owner, pid, data, mapping, coordinates="pixel")
    assert response.status_code == 200, response.text
    report = response.json()
    problems = {p["line"]: p["problem"] for p in report["problems"]}
    assert sorted(problems) == [4, 5, 6, 7, 8, 9, 10, 11, 18]
    assert "no image named 'nope.png'" in problems[4]
    assert "outside the image" in problems[5] and "outside the image" in problems[6]
    assert "not a number" in problems[7] and problems[8] == "no label"
    assert "unknown label code 'Kelp'" in problems[9]
    assert problems[10] == "duplicate of line 2; left out"
    assert "same point as line 3" in problems[11] and problems[18] == "no image name"
    assert report["problem_kinds"]["point outside the image"] == 2
    assert report["conflicts_total"] == 1 and report["ties_total"] == 1
    conflict, tie = report["conflicts"][0], report["ties"][0]
    assert (conflict["image"], conflict["row"], conflict["col"]) == (b, 0, 1)
    assert conflict["votes"] == {"Ferny": 2, "Strappy": 1} and conflict["label"] == "Ferny"
    assert conflict["lines"] == [12, 13, 14]
    assert tie["votes"] == {"Ferny": 1, "Rounded": 1} and tie["label"] is None
    assert report["points_skipped"] == 1
    stored = _cells(api, [ids[0], ids[1]])
    assert {k: v[0] for k, v in stored[ids[0]].items()} == {(0, 0): 1, (1, 2): 2}
    assert {k: v[0] for k, v in stored[ids[1]].items()} == {(0, 1): 1}  # the tie: nothing
    assert report["cells_stored"] == 3 and report["images_changed"] == 2


def test_fractional_coordinates_delimiters_and_encodings(jobs_env: JobsEnv) -> None:
    api, owner = jobs_env.api, jobs_env.owner
    pid = jobs_env.survey.project_id
    ids = jobs_env.survey.image_ids
    a = _image_name(api, ids[0])
    # Fractions of the image: (0.9, 0.9) is the bottom-right cell; 1.0 is its last pixel.
    fractions = f"image;x;y;label\n{a};0,9;0,9;Strappy\n{a};1.0;0;Ferny\n".encode()
    body = _post(api, owner, pid, fractions, preview=True).json()
    assert body["delimiter"] == ";" and body["coordinates"] == "fraction"
    assert body["points"] == 2 and body["problems_total"] == 0
    result = _post(api, owner, pid, fractions, {"Strappy": "Strappy", "Ferny": "Ferny"}).json()
    assert {k: v[0] for k, v in _cells(api, [ids[0]])[ids[0]].items()} == {(1, 2): 3, (0, 2): 1}
    assert result["cells_stored"] == 2
    # Tabs and UTF-16 (Excel's "Unicode text"), and UTF-8 with a byte-order mark.
    tabbed = f"image\tx\ty\tlabel\n{a}\t5\t40\tRounded\n".encode("utf-16")
    assert _post(api, owner, pid, tabbed, preview=True).json()["points"] == 1
    bom = f"\ufeffimage,x,y,label\n{a},5,40,Rounded\n".encode()
    assert _post(api, owner, pid, bom, preview=True).json()["points"] == 1


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ("image,x,y,label\nphoto-é.png,1,1,Ferny\n".encode("latin-1"), "not UTF-8 text"),
        (b"file|x|y|label\na.png|1|1|Ferny\n", "no point columns found"),
        (b"Name,Row,Column\na.png,1,1\n", "no point columns found"),
        (b"", "the file is empty"),
        (b'image,x,y,label\n"a.png,1,1,Ferny\n', "not valid CSV"),
        (b"\xff\xfei\x00m\x00\x00\xd8", "UTF-16"),
    ],
)
def test_unreadable_files_are_refused_whole(jobs_env: JobsEnv, data: bytes, message: str) -> None:
    api, owner = jobs_env.api, jobs_env.owner
    pid = jobs_env.survey.project_id
    for response in (
        _post(api, owner, pid, data, preview=True),
        _post(api, owner, pid, data, {"Ferny": "Ferny"}),
    ):
        body = assert_problem(response, 422)
        assert message in body["detail"] and "nothing was stored" in body["detail"]
    assert _count(api, PointImport) == _count(api, PointCodeMapping) == 0
    assert _count(api, PatchLabel) == 0


def test_bad_requests_are_refused_with_the_right_status(
    jobs_env: JobsEnv, monkeypatch: pytest.MonkeyPatch
) -> None:
    api, owner = jobs_env.api, jobs_env.owner
    pid = jobs_env.survey.project_id
    a = _image_name(api, jobs_env.survey.image_ids[0])
    data = f"image,x,y,label\n{a},5,5,Ferny\n".encode()
    url = f"/api/v1/projects/{pid}/point-imports"
    # Mapping: not JSON, not an object, a class the project lacks, Unclassified not allowed.
    for mapping_bytes, message in (
        (b"{nope", "not a JSON object"),
        (b"[1, 2]", "JSON object of code"),
        (b'{"Ferny": true}', "JSON object of code"),
        (b'{"Ferny": "Kelp"}', "unknown class 'Kelp'"),
        (b'{"Ferny": "Unclassified"}', "no Unclassified cell label"),
        (b'{"Ferny": 9}', "not a class index"),
    ):
        body = multipart([("file", "p.csv", data), ("mapping", "m.json", mapping_bytes)])
        response = api.client.post(url, content=body, headers=multipart_headers(owner))
        assert message in assert_problem(response, 422)["detail"]
    assert _count(api, PatchLabel) == _count(api, PointImport) == 0
    # Form problems.
    no_mapping = _post(api, owner, pid, data, None)
    assert "no 'mapping' field" in assert_problem(no_mapping, 422)["detail"]
    twice = multipart([("file", "a.csv", data), ("file", "b.csv", data)])
    response = api.client.post(f"{url}/preview", content=twice, headers=multipart_headers(owner))
    assert "more than once" in assert_problem(response, 422)["detail"]
    as_json = api.client.post(f"{url}/preview", json={"file": "x"}, headers=owner)
    assert_problem(as_json, 415)
    assert_problem(_post(api, owner, pid, data, preview=True, coordinates="inches"), 422)
    # Sizes: the file's own limit and the row limit.
    monkeypatch.setattr(point_views, "MAX_POINT_FILE_BYTES", 64)
    big = data + b"x" * 100
    assert (
        "larger than 64 bytes"
        in assert_problem(_post(api, owner, pid, big, preview=True), 413)["detail"]
    )
    monkeypatch.undo()
    monkeypatch.setattr(points_module, "MAX_POINT_ROWS", 3)
    many = ("image,x,y,label\n" + f"{a},5,5,Ferny\n" * 4).encode()
    assert (
        "more than 3 rows"
        in assert_problem(_post(api, owner, pid, many, preview=True), 422)["detail"]
    )
    # Roles: a viewer may not import; a stranger does not see the project.
    api.user("viewer@example.org")
    api.add_member(owner, pid, "viewer@example.org", "viewer")
    viewer = api.user("viewer2@example.org")
    api.add_member(owner, pid, "viewer2@example.org", "viewer")
    assert_problem(_post(api, viewer, pid, data, preview=True), 403)
    stranger = api.user("stranger@example.org")
    assert_problem(_post(api, stranger, pid, data, {"Ferny": "Ferny"}), 404)
    assert_problem(_post(api, {}, pid, data, preview=True), 401)
    assert_problem(_post(api, owner, 999_999, data, preview=True), 404)
    assert _count(api, PatchLabel) == _count(api, PointImport) == 0


def test_another_projects_images_are_unknown_here(jobs_env: JobsEnv, tmp_path: Path) -> None:
    api, owner = jobs_env.api, jobs_env.owner
    other = _second_project(jobs_env, tmp_path / "other", name="Other")
    with api.app.state.sessionmaker() as session:
        from app.images.models import Image

        image = session.get(Image, other.image_ids[0])
        assert image is not None
        image.original_filename = "only-in-other.png"
        session.commit()
    data = b"image,x,y,label\nonly-in-other.png,5,5,Ferny\n"
    report = _post(api, owner, jobs_env.survey.project_id, data, {"Ferny": "Ferny"}).json()
    assert report["cells_stored"] == 0 and "no image named" in report["problems"][0]["problem"]
    assert _cells(api, other.image_ids) == {}


def test_a_100k_row_file_is_read_and_reported(jobs_env: JobsEnv) -> None:
    api, owner = jobs_env.api, jobs_env.owner
    survey = jobs_env.survey
    names = {image_id: _image_name(api, image_id) for image_id in survey.image_ids}
    rng = random.Random(0)
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(["image", "x", "y", "label"])
    rows = 100_000
    for index in range(rows):
        image_id = survey.image_ids[index % len(survey.image_ids)]
        if index % 100 == 0:  # 1 % of rows point outside their image
            writer.writerow([names[image_id], WIDTH + 5, 3, "Ferny"])
            continue
        x, y = rng.uniform(0, WIDTH), rng.uniform(0, HEIGHT)
        cell = (min(int(y) // 32, ROWS - 1), min(int(x) // 32, COLS - 1))
        writer.writerow(
            [names[image_id], f"{x:.4f}", f"{y:.4f}", CLASSES[survey.truth[image_id][cell]]]
        )
    data = out.getvalue().encode()
    started = time.monotonic()
    response = _post(
        api, owner, survey.project_id, data, {c: c for c in CLASSES}, coordinates="pixel"
    )
    elapsed = time.monotonic() - started
    assert response.status_code == 200, response.text
    report = response.json()
    assert report["rows"] == rows and report["problems_total"] == rows // 100
    assert len(report["problems"]) == points_module.MAX_REPORTED_PROBLEMS
    assert report["problem_kinds"] == {"point outside the image": rows // 100}
    assert report["cells_stored"] == len(survey.image_ids) * ROWS * COLS
    assert report["conflicts_total"] == 0
    stored = _cells(api, survey.image_ids)
    for image_id in survey.image_ids:
        assert {k: v[0] for k, v in stored[image_id].items()} == survey.truth[image_id]
    assert elapsed < 120, f"a 100k-row import took {elapsed:.0f} s"
