"""Projects through HTTP: CRUD, defaults, members and roles, isolation between projects."""

from __future__ import annotations

from tests.app.conftest import Api, assert_problem
from tests.app.helpers import jpeg_bytes


def test_create_with_defaults_list_get_edit(api: Api) -> None:
    ann = api.user("ann@example.org")
    project = api.project(ann)
    assert [c["name"] for c in project["classes"]] == ["Background", "Ferny", "Rounded", "Strappy"]
    assert (project["grid_rows"], project["grid_cols"]) == (5, 8)
    assert project["role"] == "admin" and "seagrass" in project["prompts"]
    assert len({c["colour"] for c in project["classes"]}) == 4
    listed = api.client.get("/api/v1/projects", headers=ann).json()
    assert [p["id"] for p in listed] == [project["id"]]
    edited = api.client.patch(
        f"/api/v1/projects/{project['id']}",
        json={"name": "Moreton Bay 2024", "grid_rows": 4, "grid_cols": 6},
        headers=ann,
    )
    assert edited.status_code == 200, edited.text
    assert edited.json()["name"] == "Moreton Bay 2024" and edited.json()["grid_cols"] == 6
    assert api.client.get(f"/api/v1/projects/{project['id']}", headers=ann).json()["grid_rows"] == 4


def test_custom_classes_and_invalid_bodies(api: Api) -> None:
    ann = api.user("ann@example.org")
    custom = api.project(
        ann,
        classes=[
            {"name": "Background", "colour": "#999999"},
            {"name": "Seagrass", "colour": "#009E73"},
            {"name": "Fish", "colour": "#D55E00"},
        ],
        grid_rows=5,
        grid_cols=10,
    )
    assert [c["name"] for c in custom["classes"]] == ["Background", "Seagrass", "Fish"]
    for body in [
        {"name": ""},
        {"name": "x", "classes": [{"name": "Only", "colour": "#000000"}]},
        {
            "name": "x",
            "classes": [{"name": "A", "colour": "red"}, {"name": "B", "colour": "#000000"}],
        },
        {
            "name": "x",
            "classes": [{"name": "A", "colour": "#000000"}, {"name": "a", "colour": "#000000"}],
        },
        {"name": "x", "grid_rows": 0},
        {"name": "x", "grid_cols": 10_000},
    ]:
        assert_problem(api.client.post("/api/v1/projects", json=body, headers=ann), 422)


def test_class_edits_that_would_orphan_labels_are_refused(api: Api) -> None:
    ann = api.user("ann@example.org")
    project = api.project(ann)
    pid = project["id"]
    upload = api.client.post(
        f"/api/v1/projects/{pid}/images",
        files=[("files", ("a.jpg", jpeg_bytes(), "image/jpeg"))],
        headers=ann,
    )
    image_id = upload.json()["files"][0]["image_id"]
    assert (
        api.client.put(
            f"/api/v1/images/{image_id}/label", json={"label": "Strappy"}, headers=ann
        ).status_code
        == 200
    )
    three = project["classes"][:3]
    body = assert_problem(
        api.client.patch(f"/api/v1/projects/{pid}", json={"classes": three}, headers=ann), 409
    )
    assert "Strappy" in body["detail"] and "orphan" in body["detail"]
    renamed = [*three, {"name": "Zostera", "colour": "#0072B2"}]
    ok = api.client.patch(f"/api/v1/projects/{pid}", json={"classes": renamed}, headers=ann)
    assert ok.status_code == 200 and ok.json()["classes"][3]["name"] == "Zostera"
    cells = api.client.put(
        f"/api/v1/images/{image_id}/cells",
        json={"base_version": 0, "cells": [{"row": 0, "col": 0, "label": 1}]},
        headers=ann,
    )
    assert cells.status_code == 200
    regrid = api.client.patch(f"/api/v1/projects/{pid}", json={"grid_rows": 3}, headers=ann)
    assert_problem(regrid, 409)


def test_members_and_roles(api: Api) -> None:
    owner = api.user("owner@example.org")
    viewer = api.user("viewer@example.org")
    pid = api.project(owner)["id"]
    api.add_member(owner, pid, "viewer@example.org", "viewer")
    members = api.client.get(f"/api/v1/projects/{pid}/members", headers=viewer).json()
    assert {m["email"]: m["role"] for m in members} == {
        "owner@example.org": "admin",
        "viewer@example.org": "viewer",
    }
    # Viewers read but do not write.
    assert api.client.get(f"/api/v1/projects/{pid}", headers=viewer).json()["role"] == "viewer"
    assert_problem(
        api.client.patch(f"/api/v1/projects/{pid}", json={"name": "x"}, headers=viewer), 403
    )
    upload = api.client.post(
        f"/api/v1/projects/{pid}/images",
        files=[("files", ("a.jpg", jpeg_bytes(), "image/jpeg"))],
        headers=viewer,
    )
    assert_problem(upload, 403)
    vid = api.users["viewer@example.org"]
    promoted = api.client.patch(
        f"/api/v1/projects/{pid}/members/{vid}", json={"role": "annotator"}, headers=owner
    )
    assert promoted.status_code == 200
    again = api.client.post(
        f"/api/v1/projects/{pid}/members", json={"email": "viewer@example.org"}, headers=owner
    )
    assert_problem(again, 409)
    oid = api.users["owner@example.org"]
    assert_problem(api.client.delete(f"/api/v1/projects/{pid}/members/{oid}", headers=owner), 409)
    assert_problem(
        api.client.patch(
            f"/api/v1/projects/{pid}/members/{oid}", json={"role": "viewer"}, headers=owner
        ),
        409,
    )
    assert (
        api.client.delete(f"/api/v1/projects/{pid}/members/{vid}", headers=owner).status_code == 204
    )
    assert_problem(api.client.get(f"/api/v1/projects/{pid}", headers=viewer), 404)


def test_other_projects_resources_answer_404(api: Api) -> None:
    ann = api.user("ann@example.org")
    eve = api.user("eve@example.org")
    pid = api.project(ann)["id"]
    image_id = api.client.post(
        f"/api/v1/projects/{pid}/images",
        files=[("files", ("a.jpg", jpeg_bytes(), "image/jpeg"))],
        headers=ann,
    ).json()["files"][0]["image_id"]
    api.project(eve, name="Eve's")
    missing_project = assert_problem(api.client.get("/api/v1/projects/999999", headers=eve), 404)
    foreign_project = assert_problem(api.client.get(f"/api/v1/projects/{pid}", headers=eve), 404)
    # Same answer whether the project exists or not: nothing leaks.
    assert missing_project["detail"].replace("999999", str(pid)) == foreign_project["detail"]
    for method, path, body in [
        ("GET", f"/api/v1/projects/{pid}/images", None),
        ("GET", f"/api/v1/projects/{pid}/members", None),
        ("PATCH", f"/api/v1/projects/{pid}", {"name": "pwned"}),
        ("DELETE", f"/api/v1/projects/{pid}", None),
        ("POST", f"/api/v1/projects/{pid}/members", {"email": "eve@example.org", "role": "admin"}),
        ("GET", f"/api/v1/images/{image_id}", None),
        ("GET", f"/api/v1/images/{image_id}/file", None),
        ("GET", f"/api/v1/images/{image_id}/thumbnail", None),
        ("GET", f"/api/v1/images/{image_id}/cells", None),
        ("GET", f"/api/v1/images/{image_id}/history", None),
        ("PUT", f"/api/v1/images/{image_id}/label", {"label": 1}),
        ("DELETE", f"/api/v1/images/{image_id}/label", None),
        (
            "PUT",
            f"/api/v1/images/{image_id}/cells",
            {"base_version": 0, "cells": [{"row": 0, "col": 0, "label": 1}]},
        ),
        ("PATCH", f"/api/v1/images/{image_id}", {"site": "x"}),
        ("DELETE", f"/api/v1/images/{image_id}", None),
    ]:
        response = api.client.request(method, path, json=body, headers=eve)
        assert_problem(response, 404)
    # Eve's own project cannot be used to label Ann's image either.
    eve_pid = api.client.get("/api/v1/projects", headers=eve).json()[0]["id"]
    bulk = api.client.post(
        f"/api/v1/projects/{eve_pid}/image-labels",
        json={"items": [{"image_id": image_id, "label": 1}]},
        headers=eve,
    )
    assert_problem(bulk, 404)
    assert api.client.get(f"/api/v1/images/{image_id}", headers=ann).json()["label"] is None


def test_site_admin_sees_all_and_delete_project(api: Api) -> None:
    ann = api.user("ann@example.org")
    root = api.user("root@example.org", admin=True)
    pid = api.project(ann)["id"]
    assert [p["id"] for p in api.client.get("/api/v1/projects", headers=root).json()] == [pid]
    assert api.client.delete(f"/api/v1/projects/{pid}", headers=ann).status_code == 204
    assert_problem(api.client.get(f"/api/v1/projects/{pid}", headers=ann), 404)
