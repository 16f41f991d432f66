"""The smaller findings of the hostile-load probe, each reproduced: unanchored colours,
unbounded prompt sets, members added by numeric id (listing every account's email),
one-call image deletion by an annotator, ids of 2**63 in job parameters, and upload
file names that were too long or empty."""

from __future__ import annotations

from typing import Any

from tests.app.conftest import Api, assert_problem
from tests.app.helpers import multipart, multipart_headers, png_bytes

COLOURS = ["#E69F00", "#56B4E9", "#009E73", "#F0E442"]


def _classes(colour: str) -> list[dict[str, str]]:
    return [{"name": n, "colour": c} for n, c in zip("ABCD", [colour, *COLOURS[1:]], strict=True)]


def test_class_colours_are_anchored(api: Api) -> None:
    owner = api.user("owner@example.org")
    for bad in ["red;x:url(javascript:alert(1)) #FFFFFF", "#FFFFFF;x", " #FFFFFF", "#FFF"]:
        response = api.client.post(
            "/api/v1/projects", json={"name": "P", "classes": _classes(bad)}, headers=owner
        )
        assert_problem(response, 422)
    pid = api.project(owner)["id"]
    edit = api.client.patch(
        f"/api/v1/projects/{pid}", json={"classes": _classes("#000000;x")}, headers=owner
    )
    assert_problem(edit, 422)
    assert api.project(owner, classes=_classes("#abcdef"))["classes"][0]["colour"] == "#abcdef"


def test_prompt_sets_are_bounded(api: Api) -> None:
    owner = api.user("owner@example.org")
    huge: list[dict[str, Any]] = [
        {"seagrass": ["x" * 500_000]},  # under the body limit, far over the prompt one
        {"seagrass": ["a photo"] * 1000},
        {f"class{n}": ["a photo"] for n in range(1000)},
        {"seagrass": [""]},
    ]
    for prompts in huge:
        made = api.client.post(
            "/api/v1/projects", json={"name": "P", "prompts": prompts}, headers=owner
        )
        assert_problem(made, 422)
    pid = api.project(owner)["id"]
    assert_problem(
        api.client.patch(f"/api/v1/projects/{pid}", json={"prompts": huge[0]}, headers=owner), 422
    )
    ok = api.client.patch(
        f"/api/v1/projects/{pid}",
        json={"prompts": {"seagrass": ["a photo of seagrass"]}},
        headers=owner,
    )
    assert ok.status_code == 200


def test_members_come_by_email_not_by_id(api: Api) -> None:
    owner = api.user("owner@example.org")
    api.user("secret@example.org")
    pid = api.project(owner)["id"]
    members = f"/api/v1/projects/{pid}/members"
    # Trying ids no longer lists anyone's email.
    by_id = api.client.post(members, json={"user_id": 2, "role": "viewer"}, headers=owner)
    assert_problem(by_id, 422)
    assert [m["email"] for m in api.client.get(members, headers=owner).json()] == [
        "owner@example.org"
    ]


def _upload(api: Api, headers: dict[str, str], pid: int, name: str, data: bytes) -> Any:
    files = [("files", (name, data, "image/png"))]
    return api.client.post(f"/api/v1/projects/{pid}/images", files=files, headers=headers)


def test_only_project_admins_delete_images(api: Api) -> None:
    owner = api.user("owner@example.org")
    ann = api.user("ann@example.org")
    pid = api.project(owner)["id"]
    api.add_member(owner, pid, "ann@example.org", "annotator")
    image_id = _upload(api, ann, pid, "a.png", png_bytes()).json()["files"][0]["image_id"]
    assert_problem(api.client.delete(f"/api/v1/images/{image_id}", headers=ann), 403)
    assert api.client.get(f"/api/v1/images/{image_id}", headers=ann).status_code == 200
    assert api.client.delete(f"/api/v1/images/{image_id}", headers=owner).status_code == 204


def test_out_of_range_ids_in_job_parameters_are_422(api: Api) -> None:
    owner = api.user("owner@example.org")
    pid = api.project(owner)["id"]
    jobs = f"/api/v1/projects/{pid}/jobs"
    for params in [
        {"kind": "predict", "params": {"image_ids": [2**63]}},
        {"kind": "predict", "params": {"image_ids": [2**64 + 5]}},
        {"kind": "predict", "params": {"model_version_id": 2**63}},
        {"kind": "evaluate", "params": {"model_version_id": 2**31}},
        {"kind": "train_seafeats", "params": {"init": "model:99999999999"}},
    ]:
        assert_problem(api.client.post(jobs, json=params, headers=owner), 422)
    for path in [f"/api/v1/images/{2**63}", f"/api/v1/projects/{2**63}", f"{jobs}/{2**63}"]:
        assert_problem(api.client.get(path, headers=owner), 422)


def test_every_file_gets_an_outcome_whatever_its_name(api: Api) -> None:
    owner = api.user("owner@example.org")
    pid = api.project(owner)["id"]
    long_name = "x" * 5000 + ".png"
    body = multipart([("files", long_name, png_bytes(11, 11)), ("files", "", png_bytes(12, 12))])
    out = api.client.post(
        f"/api/v1/projects/{pid}/images", content=body, headers=multipart_headers(owner)
    )
    assert out.status_code == 200, out.text
    first, second = out.json()["files"]
    assert first["status"] == "stored" and len(first["filename"]) <= 255
    assert first["filename"].endswith(".png")
    assert second["status"] == "stored" and second["filename"] == "unnamed"
    # A client that leaves out an empty file name altogether still gets an outcome.
    dropped = _upload(api, owner, pid, "", png_bytes(13, 13))
    assert [f["filename"] for f in dropped.json()["files"]] == ["unnamed"]
