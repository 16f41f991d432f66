"""Survey structure: sites, surveys and transects set by metadata CSV, the metadata
editor (single and bulk) and by capture date; listed and edited; hostile input refused."""

from __future__ import annotations

import zlib
from typing import Any

from tests.app.conftest import Api, assert_problem
from tests.app.helpers import jpeg_bytes


def _colour(name: str) -> tuple[int, int, int]:
    """A colour per file name, far enough apart that JPEG keeps the files distinct."""
    code = zlib.crc32(name.encode())
    return (code % 16 * 16, code // 16 % 16 * 16, code // 256 % 16 * 16)


def upload(api: Api, headers: dict[str, str], pid: int, names: list[str], csv: bytes = b"") -> Any:
    files: list[tuple[str, tuple[str, bytes, str]]] = [
        (
            "files",
            (name, jpeg_bytes(colour=_colour(name)), "image/jpeg"),
        )
        for name in names
    ]
    if csv:
        files.append(("metadata", ("meta.csv", csv, "text/csv")))
    out = api.client.post(f"/api/v1/projects/{pid}/images", files=files, headers=headers)
    assert out.status_code == 200, out.text
    return out.json()


def images(api: Api, headers: dict[str, str], pid: int) -> dict[str, dict[str, Any]]:
    items = api.client.get(f"/api/v1/projects/{pid}/images", headers=headers).json()["items"]
    return {i["original_filename"]: i for i in items}


def test_metadata_csv_sets_survey_and_transect_with_per_row_problems(api: Api) -> None:
    ann = api.user("ann@example.org")
    pid = api.project(ann)["id"]
    upload(api, ann, pid, ["old.jpg"], b"filename,site\nold.jpg,Reef Flat\n")
    csv = (
        b"filename,site,survey,survey_date,transect\n"
        b"a.jpg,Reef Flat,March visit,2026-03-14,T1\n"
        b"b.jpg,Reef Flat,2026-09-02,,T2\n"
        b"c.jpg,reef flat,March visit,,T1\n"  # a known site spelt otherwise
        b"d.jpg,Channel,March visit,2026-03-15,\n"  # the survey is dated otherwise
        b"e.jpg,Channel,,14/03/2026,\n"  # a malformed date
        b"f.jpg,Channel,Night dive,,\n"  # a survey without a date
        b"g.jpg,Channel,,2026-03-14,\n"  # a date alone names the survey by it
    )
    report = upload(api, ann, pid, [f"{c}.jpg" for c in "abcdefg"], csv)["metadata"]
    problems = {p["line"]: p["problem"] for p in report["problems"]}
    assert sorted(problems) == [4, 5, 6], problems
    assert "did you mean 'Reef Flat'" in problems[4]
    assert "dated 2026-03-14" in problems[5]
    assert "not a date like 2026-03-14" in problems[6]
    assert report["matched"] == 4
    by_name = images(api, ann, pid)
    assert (by_name["a.jpg"]["survey"], by_name["a.jpg"]["transect"]) == ("March visit", "T1")
    assert by_name["b.jpg"]["survey"] == "2026-09-02"
    assert by_name["g.jpg"]["survey"] == "2026-03-14"
    # Nothing of a refused row is stored.
    assert [by_name[f"{n}.jpg"]["site"] for n in "cde"] == [None, None, None]
    assert [by_name[f"{n}.jpg"]["survey"] for n in "cde"] == [None, None, None]
    surveys = api.client.get(f"/api/v1/projects/{pid}/surveys", headers=ann).json()
    listed = [(s["name"], s["date"], s["images"]) for s in surveys]
    assert listed == [
        ("2026-03-14", "2026-03-14", 1),
        ("March visit", "2026-03-14", 1),
        ("2026-09-02", "2026-09-02", 1),
        ("Night dive", None, 1),
    ]
    sites = api.client.get(f"/api/v1/projects/{pid}/sites", headers=ann).json()
    counts = {s["name"]: s["images"] for s in sites}
    assert counts == {None: 3, "Channel": 2, "Reef Flat": 3}


def test_bulk_and_single_edits_set_survey_and_transect(api: Api) -> None:
    ann = api.user("ann@example.org")
    pid = api.project(ann)["id"]
    files = upload(api, ann, pid, ["a.jpg", "b.jpg", "c.jpg"])["files"]
    ids = [f["image_id"] for f in files]
    url = f"/api/v1/projects/{pid}/images"
    body = {"image_ids": ids[:2], "site": "Bay", "survey": "Spring", "transect": "T3"}
    assert api.client.patch(url, json=body, headers=ann).json() == {"updated": 2}
    one = api.client.patch(f"/api/v1/images/{ids[2]}", json={"survey": "Spring"}, headers=ann)
    assert one.status_code == 200 and one.json()["survey"] == "Spring", one.text
    by_name = images(api, ann, pid)
    assert {by_name[n]["survey_id"] for n in ("a.jpg", "b.jpg", "c.jpg")} == {
        by_name["a.jpg"]["survey_id"]
    }
    assert by_name["a.jpg"]["transect"] == "T3" and by_name["c.jpg"]["transect"] is None
    survey_id = by_name["a.jpg"]["survey_id"]
    only = api.client.get(f"{url}?survey_id={survey_id}", headers=ann).json()["items"]
    assert len(only) == 3
    cleared = api.client.patch(url, json={"image_ids": ids[:1], "survey": None}, headers=ann)
    assert cleared.status_code == 200
    assert images(api, ann, pid)["a.jpg"]["survey"] is None
    for bad in (
        {"image_ids": ids, "survey": "x" * 201},
        {"image_ids": ids, "survey": "   "},
        {"image_ids": ids, "transect": "bad\x01name"},
        {"image_ids": ids, "site": "bay"},  # "Bay" exists
        {"image_ids": ids, "survey": 5},
    ):
        assert_problem(api.client.patch(url, json=bad, headers=ann), 422)


def test_surveys_are_listed_renamed_dated_and_deleted(api: Api) -> None:
    ann = api.user("ann@example.org")
    pid = api.project(ann)["id"]
    upload(api, ann, pid, ["a.jpg"], b"filename,survey\na.jpg,Visit 1\n")
    url = f"/api/v1/projects/{pid}/surveys"
    made = api.client.post(url, json={"name": "Visit 2", "date": "2026-05-01"}, headers=ann)
    assert made.status_code == 201 and made.json()["date"] == "2026-05-01", made.text
    assert_problem(api.client.post(url, json={"name": "Visit 2"}, headers=ann), 409)
    first = next(s for s in api.client.get(url, headers=ann).json() if s["name"] == "Visit 1")
    renamed = api.client.patch(
        f"{url}/{first['id']}", json={"name": "Visit one", "date": "2026-02-01"}, headers=ann
    )
    assert renamed.status_code == 200, renamed.text
    assert renamed.json() == {**first, "name": "Visit one", "date": "2026-02-01"}
    assert images(api, ann, pid)["a.jpg"]["survey"] == "Visit one"
    taken = api.client.patch(f"{url}/{first['id']}", json={"name": "Visit 2"}, headers=ann)
    assert_problem(taken, 409)
    for bad in ({"name": ""}, {"name": None}, {"date": "soon"}, {"name": "x" * 201}):
        assert_problem(api.client.patch(f"{url}/{first['id']}", json=bad, headers=ann), 422)
    assert_problem(api.client.patch(f"{url}/999999", json={"name": "x"}, headers=ann), 404)
    assert api.client.delete(f"{url}/{first['id']}", headers=ann).status_code == 204
    assert images(api, ann, pid)["a.jpg"]["survey"] is None
    assert [s["name"] for s in api.client.get(url, headers=ann).json()] == ["Visit 2"]


def test_sites_are_renamed_and_merged(api: Api) -> None:
    ann = api.user("ann@example.org")
    pid = api.project(ann)["id"]
    upload(api, ann, pid, ["a.jpg", "b.jpg"], b"filename,site\na.jpg,North\nb.jpg,Nth\n")
    url = f"/api/v1/projects/{pid}/sites/rename"
    out = api.client.post(url, json={"name": "Nth", "new_name": "North"}, headers=ann)
    assert out.status_code == 200 and out.json() == {"updated": 1}, out.text
    sites = api.client.get(f"/api/v1/projects/{pid}/sites", headers=ann).json()
    assert [(s["name"], s["images"]) for s in sites] == [("North", 2)]
    assert_problem(api.client.post(url, json={"name": "Nth", "new_name": "X"}, headers=ann), 404)
    assert_problem(api.client.post(url, json={"name": "North", "new_name": " "}, headers=ann), 422)
    assert_problem(api.client.post(url, json={"name": ""}, headers=ann), 422)


def test_surveys_from_capture_dates(api: Api) -> None:
    ann = api.user("ann@example.org")
    pid = api.project(ann)["id"]
    csv = (
        b"filename,taken_at,survey\n"
        b"a.jpg,2026-03-14T09:00:00Z,\nb.jpg,2026-03-14T15:00:00Z,\n"
        b"c.jpg,2026-04-02T08:00:00Z,\nd.jpg,2026-04-02T08:00:00Z,Kept\n"
    )
    upload(api, ann, pid, ["a.jpg", "b.jpg", "c.jpg", "d.jpg", "e.jpg"], csv)
    out = api.client.post(f"/api/v1/projects/{pid}/surveys/by-date", headers=ann)
    assert out.status_code == 200, out.text
    assert out.json()["moved"] == 3
    assert [(s["name"], s["images"]) for s in out.json()["surveys"]] == [
        ("2026-03-14", 2),
        ("2026-04-02", 1),
    ]
    by_name = images(api, ann, pid)
    assert by_name["d.jpg"]["survey"] == "Kept" and by_name["e.jpg"]["survey"] is None
    again = api.client.post(f"/api/v1/projects/{pid}/surveys/by-date", headers=ann)
    assert again.json() == {"moved": 0, "surveys": []}


def test_other_peoples_surveys_and_roles(api: Api) -> None:
    ann = api.user("ann@example.org")
    bob = api.user("bob@example.org")
    pid = api.project(ann)["id"]
    made = api.client.post(f"/api/v1/projects/{pid}/surveys", json={"name": "V"}, headers=ann)
    sid = made.json()["id"]
    other = api.project(bob)["id"]
    assert_problem(api.client.get(f"/api/v1/projects/{pid}/surveys", headers=bob), 404)
    assert_problem(
        api.client.patch(
            f"/api/v1/projects/{other}/surveys/{sid}", json={"name": "x"}, headers=bob
        ),
        404,
    )
    assert_problem(api.client.delete(f"/api/v1/projects/{other}/surveys/{sid}", headers=bob), 404)
    api.add_member(ann, pid, "bob@example.org", "viewer")
    assert api.client.get(f"/api/v1/projects/{pid}/surveys", headers=bob).status_code == 200
    assert_problem(
        api.client.post(f"/api/v1/projects/{pid}/surveys", json={"name": "W"}, headers=bob), 403
    )
    assert_problem(api.client.post(f"/api/v1/projects/{pid}/surveys/by-date", headers=bob), 403)
    assert api.client.get(f"/api/v1/projects/{pid}/sites").status_code == 401
