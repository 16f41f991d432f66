"""What a reviewer's saves lead to (GET retraining-status, the save's own answer), Retrain
now, and the retraining's outcome in words, through races and failures: saves during a
running retraining, a failed or cancelled one, undone cells, two reviewers on one image.
No correction is lost and no second training starts at once (SQLite and PostgreSQL)."""

from __future__ import annotations

import datetime as dt
from typing import Any

from sqlalchemy import select

from app.flows.after_training import on_training_succeeded
from app.jobs.models import Job
from app.modelversions.models import ModelVersion
from tests.app.conftest import Api, assert_problem
from tests.app.retraining.conftest import FakeQueue
from tests.app.retraining.test_retraining import (
    add_images,
    finish_jobs,
    put_cells,
    trained_before,
)

ROW = [1, 1, 1, 1]


def status(api: Api, headers: dict[str, str], pid: int) -> dict[str, Any]:
    response = api.client.get(f"/api/v1/projects/{pid}/retraining-status", headers=headers)
    assert response.status_code == 200, response.text
    return dict(response.json())


def jobs_of(api: Api, pid: int) -> list[Job]:
    with api.app.state.sessionmaker() as session:
        return list(session.scalars(select(Job).where(Job.project_id == pid).order_by(Job.id)))


def setup(api: Api, images: int = 12) -> tuple[dict[str, str], int, list[int]]:
    owner = api.user("owner@example.org")
    pid = api.project(owner, grid_rows=1, grid_cols=4)["id"]
    return owner, pid, add_images(api, pid, images)


def first_retraining(
    api: Api, owner: dict[str, str], pid: int, ids: list[int], *, seafeats_only: bool = False
) -> Job:
    """After earlier trainings, five reviewed images start a retraining: that job."""
    trained_before(api, pid, ("seafeats",) if seafeats_only else ("seafeats", "seaclip"))
    if seafeats_only:
        url = f"/api/v1/projects/{pid}/retraining-policy"
        api.client.put(url, json={"kinds": ["seafeats"]}, headers=owner)
    for i in ids[:5]:
        put_cells(api, owner, i, ROW)
    (job,) = [j for j in jobs_of(api, pid) if j.state == "queued"]
    return job


def test_new_project_says_what_a_save_leads_to(api: Api, queue: FakeQueue) -> None:
    owner, pid, ids = setup(api)
    # Before any model: automatic retraining waits for Train's first one.
    first = put_cells(api, owner, ids[0], ROW)
    assert first["retraining"]["state"] == "no_model" and queue.sent == []
    assert "press Train" in first["retraining"]["text"]
    trained_before(api, pid)
    now = status(api, owner, pid)
    assert now["mode"] == "auto" and now["state"] == "waiting"
    assert now["text"] == "4 more reviewed images start a retraining."  # 1 of 5 so far
    saved = put_cells(api, owner, ids[1], ROW)["retraining"]
    assert saved["reviewed_images_needed"] == 3 and saved["text"].startswith("3 more reviewed")


def test_a_burst_of_saves_makes_one_retraining(api: Api, queue: FakeQueue) -> None:
    owner, pid, ids = setup(api)
    trained_before(api, pid)
    answers = [put_cells(api, owner, i, ROW) for i in ids[:8]]
    started = [a["trainings_started"] for a in answers if a["trainings_started"]]
    assert len(started) == 1 and list(started[0]) == ["seafeats"]
    assert [name for name, _ in queue.sent] == ["seagrass.train_seafeats"]
    running = answers[-1]["retraining"]
    assert running["state"] == "running" and running["running"]["title"] == "SeaFeats"
    # The fifth image's save started it: 20 corrections; the three after wait for the next.
    assert running["running"]["corrections"] == 20
    assert running["waiting_corrections"] == 12
    assert running["text"] == "Retraining SeaFeats with your 20 corrections"


def test_saves_during_a_retraining_start_the_next_when_it_succeeds(
    api: Api, queue: FakeQueue
) -> None:
    owner, pid, ids = setup(api)
    job = first_retraining(api, owner, pid, ids, seafeats_only=True)
    with api.app.state.sessionmaker() as session:
        running = session.get(Job, job.id)
        assert running is not None
        running.state = "running"
        session.commit()
    for i in ids[5:11]:  # six more images while it runs: counted, nothing started
        put_cells(api, owner, i, ROW)
    assert len(queue.sent) == 1
    assert status(api, owner, pid)["waiting_corrections"] == 24
    finish_jobs(api, pid)
    # Trained, not yet decided: no outcome yet, and the screens keep following it.
    deciding = status(api, owner, pid)
    assert deciding["state"] == "running" and deciding["outcome"] is None
    assert deciding["text"].startswith("Comparing the new SeaFeats with the active model")
    on_training_succeeded(api.app.state.sessionmaker, job.id, api.app.state.settings, queue)  # type: ignore[arg-type]
    assert [name for name, _ in queue.sent] == ["seagrass.train_seafeats"] * 2
    now = status(api, owner, pid)
    assert now["running"]["corrections"] == 24 and now["running"]["job_id"] != job.id


def test_a_failed_retraining_says_why_and_keeps_the_corrections(api: Api, queue: FakeQueue) -> None:
    owner, pid, ids = setup(api)
    job = first_retraining(api, owner, pid, ids)
    with api.app.state.sessionmaker() as session:
        failed = session.get(Job, job.id)
        assert failed is not None
        failed.state, failed.exclusive_key = "failed", None
        failed.error = "CUDA out of memory"
        failed.finished_at = dt.datetime.now(dt.UTC)
        session.commit()
    # The follow-up of a failure starts nothing by itself (a failing one would loop).
    on_training_succeeded(api.app.state.sessionmaker, job.id, api.app.state.settings, queue)  # type: ignore[arg-type]
    assert len(queue.sent) == 1
    outcome = status(api, owner, pid)["outcome"]
    assert outcome["job_id"] == job.id and outcome["decision"] == "failed"
    assert outcome["text"].startswith(
        "The retraining of SeaFeats with your 20 corrections failed: CUDA out of memory."
    )
    assert "your corrections are kept" in outcome["text"]
    # The corrections still count: the next save starts a retraining with all of them.
    put_cells(api, owner, ids[5], ROW)
    assert len(queue.sent) == 2
    assert status(api, owner, pid)["running"]["corrections"] == 24


def test_a_cancelled_retraining_says_so(api: Api, queue: FakeQueue) -> None:
    owner, pid, ids = setup(api)
    job = first_retraining(api, owner, pid, ids)
    cancel = api.client.post(f"/api/v1/projects/{pid}/jobs/{job.id}/cancel", headers=owner)
    assert cancel.status_code == 200, cancel.text
    outcome = status(api, owner, pid)["outcome"]
    assert outcome["decision"] == "cancelled" and "was cancelled" in outcome["text"]


def test_undone_cells_count_as_corrections(api: Api, queue: FakeQueue) -> None:
    owner, pid, ids = setup(api)
    trained_before(api, pid)
    for i in ids[:4]:
        put_cells(api, owner, i, ROW)
    assert queue.sent == []
    state = api.client.get(f"/api/v1/images/{ids[0]}/cells", headers=owner).json()
    undo = [{"row": 0, "col": c, "label": None} for c in range(4)]
    body = {"base_version": state["version"], "cells": undo}
    answer = api.client.put(f"/api/v1/images/{ids[0]}/cells", json=body, headers=owner)
    assert answer.status_code == 200 and answer.json()["cells"] == []
    # Still four images with changed cells: the undo is a change, not a fifth image.
    assert answer.json()["retraining"]["reviewed_images_needed"] == 1
    put_cells(api, owner, ids[4], ROW)
    assert status(api, owner, pid)["running"]["corrections"] == 20


def test_two_reviewers_on_one_image_lose_nothing(api: Api, queue: FakeQueue) -> None:
    owner, pid, ids = setup(api)
    second = api.user("second@example.org")
    api.add_member(owner, pid, "second@example.org", "annotator")
    trained_before(api, pid)
    for i in ids[:4]:
        put_cells(api, owner, i, ROW)
    base = api.client.get(f"/api/v1/images/{ids[4]}/cells", headers=owner).json()["version"]
    mine = [{"row": 0, "col": c, "label": 1} for c in range(2)]
    theirs = [{"row": 0, "col": c, "label": 2} for c in range(2, 4)]
    url = f"/api/v1/images/{ids[4]}/cells"
    first = api.client.put(url, json={"base_version": base, "cells": mine}, headers=owner)
    assert first.status_code == 200 and list(first.json()["trainings_started"]) == ["seafeats"]
    stale = api.client.put(url, json={"base_version": base, "cells": theirs}, headers=second)
    current = assert_problem(stale, 409)["current"]
    merged = {"base_version": current["version"], "cells": theirs}
    again = api.client.put(url, json=merged, headers=second)
    assert again.status_code == 200 and again.json()["trainings_started"] == {}
    assert len(again.json()["cells"]) == 4  # both reviewers' cells
    assert len(queue.sent) == 1  # no second training at once
    assert again.json()["retraining"]["waiting_corrections"] == 2  # for the next one


def test_retrain_now_by_hand(api: Api, queue: FakeQueue) -> None:
    owner, pid, ids = setup(api)
    url = f"/api/v1/projects/{pid}/retrain"
    refused = assert_problem(api.client.post(url, headers=owner), 409)
    assert "press Train" in refused["detail"]
    trained_before(api, pid)
    api.client.put(
        f"/api/v1/projects/{pid}/retraining-policy", json={"mode": "manual"}, headers=owner
    )
    saved = put_cells(api, owner, ids[0], ROW)
    assert saved["retraining"]["state"] == "manual" and "Retrain now" in saved["retraining"]["text"]
    for i in ids[1:8]:
        put_cells(api, owner, i, ROW)
    assert queue.sent == []  # by hand: saves start nothing
    started = api.client.post(url, headers=owner)
    assert started.status_code == 202, started.text
    assert started.json()["running"]["corrections"] == 32
    again = assert_problem(api.client.post(url, headers=owner), 409)
    assert again["existing_job"]["id"] == started.json()["running"]["job_id"]
    viewer = api.user("viewer@example.org")
    api.add_member(owner, pid, "viewer@example.org", "viewer")
    assert_problem(api.client.post(url, headers=viewer), 403)
    assert status(api, viewer, pid)["state"] == "running"
    assert_problem(api.client.post("/api/v1/projects/99999/retrain", headers=owner), 404)


def _finished_with(api: Api, pid: int, job_id: int, evaluation: dict[str, Any]) -> None:
    with api.app.state.sessionmaker() as session:
        version = ModelVersion(
            project_id=pid, kind="seafeats", metrics={"held_out_eval": evaluation}
        )
        session.add(version)
        session.flush()
        job = session.get(Job, job_id)
        assert job is not None
        job.state, job.exclusive_key = "succeeded", None
        job.finished_at = dt.datetime.now(dt.UTC)
        job.result = {
            "model_version_id": version.id,
            "held_out_decision": evaluation["decision"],
            "predict_job_ids": [99] if evaluation["decision"] == "promoted" else None,
        }
        session.commit()


def test_outcome_names_the_scores(api: Api, queue: FakeQueue) -> None:
    owner, pid, ids = setup(api)
    job = first_retraining(api, owner, pid, ids, seafeats_only=True)
    better = {
        "decision": "promoted",
        "candidate": {"f1": 0.93},
        "active": {"f1": 0.89},
        "held_out_images": 3,
    }
    _finished_with(api, pid, job.id, better)
    assert status(api, owner, pid)["outcome"]["text"] == (
        "Your 20 corrections: held-out F1 89 -> 93; the new SeaFeats now serves; "
        "every photo's patch map is being redone with it."
    )
    for i in ids[5:10]:
        put_cells(api, owner, i, ROW)
    (job,) = [j for j in jobs_of(api, pid) if j.state == "queued"]
    worse = {
        "decision": "kept",
        "candidate": {"f1": 0.886},
        "active": {"f1": 0.89},
        "held_out_images": 3,
        "reason": "held-out F1 88.60 vs 89.00",
        "what_next": "",
    }
    _finished_with(api, pid, job.id, worse)
    text = status(api, owner, pid)["outcome"]["text"]
    assert text.startswith(
        "Kept the current model: the new SeaFeats (your 20 corrections) scored 0.4 F1 "
        "points lower on 3 held-out images; review more of them."
    )


def test_a_promotion_before_anything_is_scored_says_so(api: Api, queue: FakeQueue) -> None:
    owner, pid, ids = setup(api)
    job = first_retraining(api, owner, pid, ids, seafeats_only=True)
    unscored = {
        "decision": "promoted",
        "reason": "not scored yet (no image marked for scoring is reviewed)",
        "what_next": "review img_0005.png, the image marked for scoring",
    }
    _finished_with(api, pid, job.id, unscored)
    assert status(api, owner, pid)["outcome"]["text"] == (
        "Your 20 corrections: the new SeaFeats now serves; every photo's patch map is being "
        "redone with it. It is not scored yet on photos it did not learn from: review "
        "img_0005.png, the image marked for scoring."
    )
