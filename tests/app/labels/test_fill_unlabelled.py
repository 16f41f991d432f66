"""Folder tags applied again on a re-upload fill untagged images and leave tags alone."""

from __future__ import annotations

from tests.app.conftest import Api
from tests.app.helpers import jpeg_bytes


def test_only_unlabelled_tags_the_untagged_and_keeps_existing_tags(api: Api) -> None:
    ann = api.user("ann@example.org")
    pid = api.project(ann)["id"]
    files = [
        ("files", (f"img{i}.jpg", jpeg_bytes(colour=(i * 40, 90, 7)), "image/jpeg"))
        for i in range(3)
    ]
    out = api.client.post(f"/api/v1/projects/{pid}/images", files=files, headers=ann)
    a, b, c = [f["image_id"] for f in out.json()["files"]]
    api.client.post(
        f"/api/v1/projects/{pid}/image-labels",
        json={"items": [{"image_id": a, "label": "Ferny"}]},
        headers=ann,
    )
    body = {
        "only_unlabelled": True,
        "items": [{"image_id": i, "label": "Strappy"} for i in (a, b, c)],
    }
    out = api.client.post(f"/api/v1/projects/{pid}/image-labels", json=body, headers=ann)
    assert out.status_code == 200, out.text
    result = out.json()
    assert result["updated"] == 2 and result["unchanged"] == 1
    assert sorted(result["updated_ids"]) == sorted([b, c])
    names = {r["image_id"]: r["label_name"] for r in result["labels"]}
    assert names == {a: "Ferny", b: "Strappy", c: "Strappy"}
    # Without the flag a bulk write still overwrites, as before.
    body["only_unlabelled"] = False
    out = api.client.post(f"/api/v1/projects/{pid}/image-labels", json=body, headers=ann)
    assert out.json()["updated_ids"] == [a]
