"""Many surveys renamed and dated in one save, whole or not at all, with one message per
refused row; the count and list of images without a site, survey or transect."""

from __future__ import annotations

from typing import Any

from tests.app.conftest import Api, assert_problem
from tests.app.images.test_surveys import images, upload


def _surveys(api: Api, headers: dict[str, str], pid: int) -> list[tuple[str, str | None]]:
    listed = api.client.get(f"/api/v1/projects/{pid}/surveys", headers=headers).json()
    return sorted((s["name"], s["date"]) for s in listed)


def _ids(api: Api, headers: dict[str, str], pid: int) -> dict[str, int]:
    listed = api.client.get(f"/api/v1/projects/{pid}/surveys", headers=headers).json()
    return {s["name"]: s["id"] for s in listed}


def _project(api: Api) -> tuple[dict[str, str], int]:
    ann = api.user("ann@example.org")
    pid = api.project(ann)["id"]
    csv = b"filename,site,survey\na.jpg,North,Visit 1\nb.jpg,North,Visit 2\nc.jpg,,Visit 3\n"
    upload(api, ann, pid, ["a.jpg", "b.jpg", "c.jpg", "d.jpg"], csv)
    return ann, pid


def test_surveys_are_renamed_and_dated_together(api: Api) -> None:
    ann, pid = _project(api)
    ids = _ids(api, ann, pid)
    body = {
        "surveys": [
            {"id": ids["Visit 1"], "name": "Visit 2", "date": "2026-03-14"},
            {"id": ids["Visit 2"], "name": "Visit 1"},  # a swap of names
            {"id": ids["Visit 3"], "date": "2026-09-02T10:00:00Z"},
        ]
    }
    out = api.client.patch(f"/api/v1/projects/{pid}/surveys", json=body, headers=ann)
    assert out.status_code == 200, out.text
    assert out.json()["updated"] == 3
    assert [s["name"] for s in out.json()["surveys"]] == ["Visit 2", "Visit 3", "Visit 1"]
    by_name = images(api, ann, pid)
    assert (by_name["a.jpg"]["survey"], by_name["b.jpg"]["survey"]) == ("Visit 2", "Visit 1")
    # A null date clears it; a row that changes nothing is not counted.
    body = {"surveys": [{"id": ids["Visit 1"], "date": None}, {"id": ids["Visit 3"]}]}
    out = api.client.patch(f"/api/v1/projects/{pid}/surveys", json=body, headers=ann)
    assert out.json()["updated"] == 1, out.text
    assert ("Visit 2", None) in _surveys(api, ann, pid)


def test_a_refused_row_stores_nothing_and_says_which_row(api: Api) -> None:
    ann, pid = _project(api)
    ids = _ids(api, ann, pid)
    before = _surveys(api, ann, pid)
    url = f"/api/v1/projects/{pid}/surveys"
    body: dict[str, Any] = {
        "surveys": [
            {"id": ids["Visit 1"], "name": "March", "date": "2026-03-14"},  # fine alone
            {"id": ids["Visit 2"], "date": "14/03/2026"},
            {"id": ids["Visit 3"], "name": "Visit 1"},  # free: row 1 renames Visit 1
        ]
    }
    found = assert_problem(api.client.patch(url, json=body, headers=ann), 422)
    assert [(e["row"], e["id"]) for e in found["errors"]] == [(2, ids["Visit 2"])]
    assert "not a date like 2026-03-14" in found["errors"][0]["problem"]
    assert "row 2" in found["detail"] and "nothing was saved" in found["detail"]
    assert _surveys(api, ann, pid) == before
    cases: list[tuple[dict[str, Any], int, str]] = [
        ({"id": ids["Visit 1"], "name": "Visit 2"}, 1, "already named 'Visit 2'"),
        ({"id": ids["Visit 1"], "name": "  "}, 1, "name is empty"),
        ({"id": ids["Visit 1"], "name": None}, 1, "needs a name"),
        ({"id": ids["Visit 1"], "name": "bad\x07name"}, 1, "control character"),
        ({"id": ids["Visit 1"], "name": "x" * 201}, 1, "longer than 200"),
        ({"id": ids["Visit 1"], "date": "2026-02-30"}, 1, "not a date"),
    ]
    for row, at, words in cases:
        body = {"surveys": [{"id": ids["Visit 3"], "date": "2026-01-01"}, row]}
        found = assert_problem(api.client.patch(url, json=body, headers=ann), 422)
        assert [e["row"] for e in found["errors"]] == [at + 1], found
        assert words in found["errors"][0]["problem"], found
    # Two rows taking one new name, and one survey listed twice.
    body = {
        "surveys": [
            {"id": ids["Visit 1"], "name": "Same"},
            {"id": ids["Visit 2"], "name": "Same"},
            {"id": ids["Visit 2"], "date": "2026-01-01"},
        ]
    }
    found = assert_problem(api.client.patch(url, json=body, headers=ann), 422)
    assert [e["row"] for e in found["errors"]] == [1, 2, 3], found
    assert _surveys(api, ann, pid) == before
    for bad in ({"surveys": []}, {"surveys": "x"}, {}, {"surveys": [{"name": "x"}]}):
        assert_problem(api.client.patch(url, json=bad, headers=ann), 422)
    assert _surveys(api, ann, pid) == before


def test_unknown_and_other_peoples_surveys(api: Api) -> None:
    ann, pid = _project(api)
    ids = _ids(api, ann, pid)
    bob = api.user("bob@example.org")
    other = api.project(bob)["id"]
    theirs = api.client.post(
        f"/api/v1/projects/{other}/surveys", json={"name": "Theirs"}, headers=bob
    ).json()["id"]
    url = f"/api/v1/projects/{pid}/surveys"
    before = _surveys(api, ann, pid)
    body = {"surveys": [{"id": ids["Visit 1"], "name": "X"}, {"id": theirs, "name": "Y"}]}
    found = assert_problem(api.client.patch(url, json=body, headers=ann), 404)
    assert [e["row"] for e in found["errors"]] == [2]
    body = {"surveys": [{"id": 999999, "name": "Y"}]}
    assert_problem(api.client.patch(url, json=body, headers=ann), 404)
    assert _surveys(api, ann, pid) == before
    # Bob cannot see ann's project; as a viewer he cannot edit it.
    body = {"surveys": [{"id": ids["Visit 1"], "name": "Bob's"}]}
    assert_problem(api.client.patch(url, json=body, headers=bob), 404)
    assert_problem(api.client.get(f"{url}/unplaced", headers=bob), 404)
    api.add_member(ann, pid, "bob@example.org", "viewer")
    assert_problem(api.client.patch(url, json=body, headers=bob), 403)
    assert api.client.get(f"{url}/unplaced", headers=bob).status_code == 200
    assert _surveys(api, ann, pid) == before


def test_images_without_a_site_survey_or_transect(api: Api) -> None:
    ann, pid = _project(api)
    out = api.client.get(f"/api/v1/projects/{pid}/surveys/unplaced", headers=ann)
    assert out.json() == {"images": 4, "no_site": 2, "no_survey": 1, "no_transect": 4}
    url = f"/api/v1/projects/{pid}/images"
    for part, names in (("site", ["c.jpg", "d.jpg"]), ("survey", ["d.jpg"])):
        items = api.client.get(url, params={"without": part}, headers=ann).json()["items"]
        assert sorted(i["original_filename"] for i in items) == names
    assert_problem(api.client.get(url, params={"without": "depth"}, headers=ann), 422)
