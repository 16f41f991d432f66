"""Image labels (single, bulk), cells with optimistic concurrency, and the audit trail."""

from __future__ import annotations

import threading
from typing import Any

from fastapi.testclient import TestClient

from app.modelversions.models import ModelVersion
from tests.app.conftest import Api, assert_problem
from tests.app.helpers import jpeg_bytes


def _project_with_images(
    api: Api, count: int = 1, **project: Any
) -> tuple[dict[str, str], int, list[int]]:
    ann = api.user("ann@example.org")
    pid = api.project(ann, **project)["id"]
    files = [
        ("files", (f"{i}.jpg", jpeg_bytes(colour=(i * 60 % 256, 9, 200)), "image/jpeg"))
        for i in range(count)
    ]
    out = api.client.post(f"/api/v1/projects/{pid}/images", files=files, headers=ann)
    assert [f["status"] for f in out.json()["files"]] == ["stored"] * count
    return ann, pid, [f["image_id"] for f in out.json()["files"]]


def test_set_change_clear_image_label_with_history(api: Api) -> None:
    ann, _, (image_id,) = _project_with_images(api)
    url = f"/api/v1/images/{image_id}/label"
    first = api.client.put(url, json={"label": "Strappy"}, headers=ann)
    assert first.status_code == 200
    assert first.json()["label"] == 3 and first.json()["label_name"] == "Strappy"
    assert api.client.put(url, json={"label": 1}, headers=ann).json()["label_name"] == "Ferny"
    assert api.client.put(url, json={"label": 1}, headers=ann).status_code == 200  # no-op
    assert api.client.get(url, headers=ann).json()["label"] == 1
    assert api.client.delete(url, headers=ann).status_code == 204
    assert api.client.get(url, headers=ann).json()["label"] is None
    for bad in [{"label": 4}, {"label": -1}, {"label": "Kelp"}, {"label": None}, {}]:
        assert_problem(api.client.put(url, json=bad, headers=ann), 422)
    history = api.client.get(f"/api/v1/images/{image_id}/history", headers=ann).json()
    # Newest first; the repeated label wrote nothing.
    assert [(e["old_label"], e["new_label"]) for e in history] == [(1, None), (3, 1), (None, 3)]
    assert all(e["row"] is None and e["source"] == "human" for e in history)
    assert {e["user_id"] for e in history} == {api.users["ann@example.org"]}


def test_bulk_image_labels(api: Api) -> None:
    ann, pid, ids = _project_with_images(api, 3)
    url = f"/api/v1/projects/{pid}/image-labels"
    body = {
        "items": [
            {"image_id": ids[0], "label": "Ferny"},
            {"image_id": ids[1], "label": 2},
            {"image_id": ids[2], "label": None},
        ]
    }
    out = api.client.post(url, json=body, headers=ann)
    assert out.status_code == 200, out.text
    assert out.json()["updated"] == 2 and out.json()["unchanged"] == 1
    assert [x["label"] for x in out.json()["labels"]] == [1, 2, None]
    # All-or-nothing: one bad label or unknown image changes nothing.
    bad = {"items": [{"image_id": ids[2], "label": 3}, {"image_id": ids[0], "label": "Kelp"}]}
    assert_problem(api.client.post(url, json=bad, headers=ann), 422)
    unknown = {"items": [{"image_id": ids[2], "label": 3}, {"image_id": 987654, "label": 1}]}
    assert (
        "987654" in assert_problem(api.client.post(url, json=unknown, headers=ann), 404)["detail"]
    )
    dup = {"items": [{"image_id": ids[2], "label": 3}, {"image_id": ids[2], "label": 1}]}
    assert_problem(api.client.post(url, json=dup, headers=ann), 422)
    assert api.client.get(f"/api/v1/images/{ids[2]}/label", headers=ann).json()["label"] is None
    assert_problem(api.client.post(url, json={"items": []}, headers=ann), 422)


def _register_version(api: Api, project_id: int) -> int:
    with api.app.state.sessionmaker() as session:
        version = ModelVersion(project_id=project_id, kind="seafeats")
        session.add(version)
        session.commit()
        return version.id


def test_cells_versioning_and_stale_write_gets_409_with_current_state(api: Api) -> None:
    ann, pid, (image_id,) = _project_with_images(api, grid_rows=2, grid_cols=3)
    version_id = _register_version(api, pid)
    url = f"/api/v1/images/{image_id}/cells"
    assert api.client.get(url, headers=ann).json() == {
        "image_id": image_id,
        "version": 0,
        "saved_by": None,
        "rows": 2,
        "cols": 3,
        "cells": [],
    }
    v1 = api.client.put(
        url,
        json={
            "base_version": 0,
            "cells": [{"row": 0, "col": 0, "label": "Ferny"}, {"row": 1, "col": 2, "label": 0}],
        },
        headers=ann,
    )
    assert v1.status_code == 200 and v1.json()["version"] == 1
    stale = api.client.put(
        url,
        json={"base_version": 0, "cells": [{"row": 0, "col": 0, "label": "Strappy"}]},
        headers=ann,
    )
    problem = assert_problem(stale, 409)
    assert problem["current"]["version"] == 1
    assert [(c["row"], c["col"], c["label"]) for c in problem["current"]["cells"]] == [
        (0, 0, 1),
        (1, 2, 0),
    ]
    v2 = api.client.put(
        url,
        json={
            "base_version": 1,
            "cells": [
                {
                    "row": 0,
                    "col": 0,
                    "label": "Strappy",
                    "source": "model",
                    "model_version_id": version_id,
                    "from_prediction": True,
                },
                {"row": 1, "col": 2, "label": None},
            ],
        },
        headers=ann,
    )
    assert v2.status_code == 200 and v2.json()["version"] == 2
    (cell,) = v2.json()["cells"]
    assert (cell["label"], cell["source"], cell["model_version_id"], cell["from_prediction"]) == (
        3,
        "model",
        version_id,
        True,
    )
    history = api.client.get(f"/api/v1/images/{image_id}/history", headers=ann).json()
    assert [
        (e["row"], e["col"], e["old_label"], e["new_label"], e["labels_version"]) for e in history
    ] == [(1, 2, 0, None, 2), (0, 0, 1, 3, 2), (1, 2, None, 0, 1), (0, 0, None, 1, 1)]
    assert history[1]["source"] == "model" and history[1]["model_version_id"] == version_id
    detail = api.client.get(f"/api/v1/images/{image_id}", headers=ann).json()
    assert detail["labels_version"] == 2 and detail["review_state"] == "partly"


def test_invalid_cells_are_422_and_change_nothing(api: Api) -> None:
    ann, _, (image_id,) = _project_with_images(api, grid_rows=2, grid_cols=2)
    url = f"/api/v1/images/{image_id}/cells"
    for cells in [
        [{"row": 2, "col": 0, "label": 1}],
        [{"row": 0, "col": 5, "label": 1}],
        [{"row": -1, "col": 0, "label": 1}],
        [{"row": 0, "col": 0, "label": 9}],
        [{"row": 0, "col": 0, "label": "Kelp"}],
        [{"row": 0, "col": 0, "label": 1}, {"row": 0, "col": 0, "label": 2}],
        [{"row": 0, "col": 0, "label": 1, "source": "oracle"}],
        [],
    ]:
        response = api.client.put(url, json={"base_version": 0, "cells": cells}, headers=ann)
        assert_problem(response, 422)
    assert_problem(
        api.client.put(url, json={"cells": [{"row": 0, "col": 0, "label": 1}]}, headers=ann), 422
    )
    assert api.client.get(url, headers=ann).json()["version"] == 0


def test_cells_naming_a_model_of_another_project_or_none_are_404_and_change_nothing(
    api: Api,
) -> None:
    ann, pid, (image_id,) = _project_with_images(api, grid_rows=2, grid_cols=2)
    own = _register_version(api, pid)
    other_project = api.project(ann, name="Another survey")["id"]
    foreign = _register_version(api, other_project)
    url = f"/api/v1/images/{image_id}/cells"
    for bad in (foreign, foreign + 1000):
        cells = [
            {"row": 0, "col": 0, "label": 1, "model_version_id": own},
            {"row": 1, "col": 1, "label": 2, "source": "model", "model_version_id": bad},
        ]
        response = api.client.put(url, json={"base_version": 0, "cells": cells}, headers=ann)
        detail = assert_problem(response, 404)["detail"]
        assert f"model version {bad} not found in project {pid}" in detail
    state = api.client.get(url, headers=ann).json()
    assert state["version"] == 0 and state["cells"] == []
    assert api.client.get(f"/api/v1/images/{image_id}/history", headers=ann).json() == []
    ok = api.client.put(
        url,
        json={
            "base_version": 0,
            "cells": [{"row": 0, "col": 0, "label": 1, "model_version_id": own}],
        },
        headers=ann,
    )
    assert ok.status_code == 200 and ok.json()["cells"][0]["model_version_id"] == own


def test_viewer_cannot_write_labels(api: Api) -> None:
    ann, pid, (image_id,) = _project_with_images(api)
    viewer = api.user("viewer@example.org")
    api.add_member(ann, pid, "viewer@example.org", "viewer")
    assert api.client.get(f"/api/v1/images/{image_id}/cells", headers=viewer).status_code == 200
    assert_problem(
        api.client.put(f"/api/v1/images/{image_id}/label", json={"label": 1}, headers=viewer), 403
    )
    assert_problem(
        api.client.put(
            f"/api/v1/images/{image_id}/cells",
            json={"base_version": 0, "cells": [{"row": 0, "col": 0, "label": 1}]},
            headers=viewer,
        ),
        403,
    )


def test_two_reviewers_at_once_one_gets_409_and_nothing_is_lost(api: Api) -> None:
    ann, pid, (image_id,) = _project_with_images(api, grid_rows=2, grid_cols=2)
    bob = api.user("bob@example.org")
    api.add_member(ann, pid, "bob@example.org", "annotator")
    url = f"/api/v1/images/{image_id}/cells"
    barrier = threading.Barrier(2)
    results: dict[str, Any] = {}

    def review(name: str, headers: dict[str, str], cell: dict[str, int]) -> None:
        with TestClient(api.app) as client:
            barrier.wait()
            results[name] = client.put(
                url, json={"base_version": 0, "cells": [cell]}, headers=headers
            )

    edits = {"ann": {"row": 0, "col": 0, "label": 1}, "bob": {"row": 1, "col": 1, "label": 2}}
    threads = [
        threading.Thread(target=review, args=("ann", ann, edits["ann"])),
        threading.Thread(target=review, args=("bob", bob, edits["bob"])),
    ]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(60)
    statuses = sorted(r.status_code for r in results.values())
    assert statuses == [200, 409], {k: r.text for k, r in results.items()}
    loser = next(name for name, r in results.items() if r.status_code == 409)
    current = results[loser].json()["current"]
    assert current["version"] == 1
    # The loser reapplies on the version it was shown; both edits survive.
    retry = api.client.put(
        url,
        json={"base_version": current["version"], "cells": [edits[loser]]},
        headers=ann if loser == "ann" else bob,
    )
    assert retry.status_code == 200
    final = {(c["row"], c["col"]): (c["label"], c["reviewed_by"]) for c in retry.json()["cells"]}
    assert final == {
        (0, 0): (1, api.users["ann@example.org"]),
        (1, 1): (2, api.users["bob@example.org"]),
    }
    assert retry.json()["version"] == 2
    history = api.client.get(f"/api/v1/images/{image_id}/history", headers=ann).json()
    assert len(history) == 2
