"""A class renamed in the project settings keeps its place in the project's class
groups (class i stays class i, as its labels do); a removed class still in a group is
refused with the group named."""

from __future__ import annotations

from tests.app.conftest import Api, assert_problem

CLASSES = [
    {"name": "Background", "colour": "#999999"},
    {"name": "Ferny", "colour": "#E69F00"},
    {"name": "Rounded", "colour": "#56B4E9"},
    {"name": "Strappy", "colour": "#009E73"},
]


def test_renamed_classes_stay_in_their_groups(api: Api) -> None:
    owner = api.user("owner@lab.org")
    pid = api.project(owner, classes=CLASSES)["id"]
    url = f"/api/v1/projects/{pid}"
    groups = {"Broad": ["Ferny", "Rounded"], "Thin": ["Strappy"]}
    assert api.client.patch(url, json={"class_groups": groups}, headers=owner).status_code == 200
    renamed = [*CLASSES[:2], {**CLASSES[2], "name": "Oval"}, {**CLASSES[3], "name": "Zostera"}]
    out = api.client.patch(url, json={"classes": renamed}, headers=owner)
    assert out.status_code == 200, out.text
    assert out.json()["class_groups"] == {"Broad": ["Ferny", "Oval"], "Thin": ["Zostera"]}
    # Groups sent with the change are taken as sent.
    body = {"classes": CLASSES, "class_groups": {"Broad": ["Ferny"]}}
    out = api.client.patch(url, json=body, headers=owner)
    assert out.json()["class_groups"] == {"Broad": ["Ferny"]}, out.text
    # A removed class that a group still holds: refused, the group named, nothing stored.
    # (Classes are kept by place, as labels are: removing the last class removes it.)
    body = {"class_groups": {"Broad": ["Ferny"], "Thin": ["Strappy"]}}
    assert api.client.patch(url, json=body, headers=owner).status_code == 200
    out = api.client.patch(url, json={"classes": CLASSES[:3]}, headers=owner)
    found = assert_problem(out, 422)
    assert "'Thin'" in found["detail"] and "Cover settings" in found["detail"], found
    assert api.client.get(url, headers=owner).json()["classes"] == CLASSES
