"""Retraining policy API (SQLite and PostgreSQL), the held-out split, the automatic
trigger through label writes, and the promotion decision."""

from __future__ import annotations

import datetime as dt
import hashlib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from sqlalchemy import select

from app.flows.promotion import decide_promotion
from app.images.models import Image
from app.jobs.models import Job
from app.labels.models import PatchLabel
from app.projects.models import Project
from app.retraining import service
from app.retraining.schemas import PolicyWrite
from ml.options import SEAFEATS_EPOCHS, SEAFEATS_FINETUNE_EPOCHS
from tests.app.conftest import Api, assert_problem
from tests.app.retraining.conftest import FakeQueue
from tests.support.factories import add_model_version


def add_images(api: Api, project_id: int, count: int, start: int = 0) -> list[int]:
    with api.app.state.sessionmaker() as session:
        images = [
            Image(
                project_id=project_id,
                sha256=hashlib.sha256(f"image-{i}".encode()).hexdigest(),
                original_filename=f"img_{i}.png",
                width=96,
                height=64,
                size_bytes=100,
                mime="image/png",
            )
            for i in range(start, start + count)
        ]
        session.add_all(images)
        session.commit()
        return [i.id for i in images]


def review(api: Api, project_id: int, image_ids: list[int]) -> None:
    with api.app.state.sessionmaker() as session:
        for image_id in image_ids:
            session.add(PatchLabel(image_id=image_id, row=0, col=0, label=1))
        session.commit()


def trained_before(
    api: Api, project_id: int, kinds: tuple[str, ...] = ("seafeats", "seaclip")
) -> None:
    """Finished trainings of ``kinds`` an hour ago: automatic retraining retrains (Train
    makes a project's first model), counting the reviews since these."""
    when = dt.datetime.now(dt.UTC) - dt.timedelta(hours=1)
    with api.app.state.sessionmaker() as session:
        for kind in kinds:
            session.add(
                Job(
                    project_id=project_id,
                    kind=f"train_{kind}",
                    state="succeeded",
                    created_at=when,
                    updated_at=when,
                    finished_at=when,
                    inputs={},
                    result={},
                )
            )
        session.commit()


def finish_jobs(api: Api, project_id: int, state: str = "succeeded") -> None:
    with api.app.state.sessionmaker() as session:
        for job in session.scalars(
            select(Job).where(Job.project_id == project_id, Job.state.in_(["queued", "running"]))
        ):
            job.state, job.exclusive_key = state, None
            job.finished_at = dt.datetime.now(dt.UTC)
        session.commit()


def put_cells(
    api: Api, headers: dict[str, str], image_id: int, labels: list[int]
) -> dict[str, Any]:
    state = api.client.get(f"/api/v1/images/{image_id}/cells", headers=headers).json()
    cells = [{"row": 0, "col": c, "label": lab} for c, lab in enumerate(labels)]
    response = api.client.put(
        f"/api/v1/images/{image_id}/cells",
        json={"base_version": state["version"], "cells": cells},
        headers=headers,
    )
    assert response.status_code == 200, response.text
    return dict(response.json())


def test_policy_defaults_update_and_access(api: Api) -> None:
    owner = api.user("owner@example.org")
    project = api.project(owner, grid_rows=2, grid_cols=3)
    url = f"/api/v1/projects/{project['id']}/retraining-policy"
    body = api.client.get(url, headers=owner).json()
    # A new project retrains by itself after a review batch.
    assert body["mode"] == "auto" and body["frozen"] is False
    assert (body["min_new_cells"], body["min_new_image_labels"]) == (200, 50)
    assert body["min_new_reviewed_images"] == 5 == body["defaults"]["min_new_reviewed_images"]
    assert body["defaults"]["min_new_cells"] == 200 and body["held_out_share"] == 0.2
    assert body["promote_margin_f1_points"] == 1.0 and body["kinds"] == ["seafeats", "seaclip"]
    nxt = body["next_training"]
    assert nxt["due"] is False and [k["kind"] for k in nxt["kinds"]] == ["seafeats", "seaclip"]
    assert nxt["kinds"][0]["reason"].startswith("no model of this kind yet: Train makes the first")
    assert nxt["kinds"][0]["cells_needed"] == 200
    assert body["held_out"] == {
        "share": 0.2,
        "reviewed_images": 0,
        "held_out_images": 0,
        "image_ids": [],
    }

    changed = api.client.put(
        url,
        json={
            "mode": "auto",
            "min_new_cells": 7,
            "train_params": {"seafeats": {"epochs": 2, "patch_size": 32}},
        },
        headers=owner,
    )
    assert changed.status_code == 200, changed.text
    body = changed.json()
    assert body["mode"] == "auto" and body["min_new_cells"] == 7
    assert body["min_new_image_labels"] == 50  # left out: kept
    # Stored as given; what is left out follows the defaults the policy shows.
    assert body["train_params"] == {"seafeats": {"epochs": 2, "patch_size": 32}}
    defaults = body["defaults"]
    assert defaults["train_params"]["seafeats"]["init"] == "active"  # the job schema's
    assert defaults["train_params"]["seafeats"]["reviewed_weight"] == 5.0
    assert defaults["train_params"]["seafeats"]["epochs"] == SEAFEATS_EPOCHS
    assert defaults["train_params"]["seafeats"]["freeze_encoder"] is False
    assert defaults["finetune_params"] == {
        "seafeats": {"epochs": SEAFEATS_FINETUNE_EPOCHS, "freeze_encoder": True}
    }
    trained_before(api, project["id"])
    reason = api.client.get(url, headers=owner).json()["next_training"]["kinds"][0]["reason"]
    assert "starts after 5 more reviewed images, 7 more reviewed cells or 50 more image" in reason
    assert api.client.get(url, headers=owner).json()["min_new_cells"] == 7  # stored

    viewer = api.user("viewer@example.org")
    api.add_member(owner, project["id"], "viewer@example.org", "viewer")
    assert api.client.get(url, headers=viewer).status_code == 200
    assert_problem(api.client.put(url, json={"frozen": True}, headers=viewer), 403)
    stranger = api.user("stranger@example.org")
    assert_problem(api.client.get(url, headers=stranger), 404)
    assert_problem(api.client.get(url), 401)


@pytest.mark.parametrize(
    "body",
    [
        {"mode": "sometimes"},
        {"min_new_cells": 0},
        {"min_new_image_labels": -3},
        {"held_out_share": 1.5},
        {"held_out_share": "lots"},
        {"kinds": []},
        {"kinds": ["seafeats", "seafeats"]},
        {"kinds": ["yolo"]},
        {"promote_margin_f1_points": 1e9},
        {"train_params": {"seafeats": {"image_ids": [1]}}},
        {"train_params": {"seafeats": {"epochs": "many"}}},
        {"train_params": {"seafeats": {"freeze_encoder": "sometimes"}}},
        {"train_params": {"seaclip": {"freeze_encoder": True}}},
        {"train_params": {"seaclip": {"threshold": 0.5}}},
        {"train_params": {"predict": {}}},
        {"unknown": 1},
    ],
)
def test_policy_hostile_input(api: Api, body: dict[str, Any]) -> None:
    owner = api.user("owner@example.org")
    project = api.project(owner)
    url = f"/api/v1/projects/{project['id']}/retraining-policy"
    detail = assert_problem(api.client.put(url, json=body, headers=owner), 422)["detail"]
    assert "\n" not in detail
    assert api.client.get(url, headers=owner).json()["updated_at"] is None  # nothing stored


def test_policy_hostile_paths(api: Api) -> None:
    owner = api.user("owner@example.org")
    assert_problem(api.client.get("/api/v1/projects/99999/retraining-policy", headers=owner), 404)
    response = api.client.get("/api/v1/projects/abc/retraining-policy", headers=owner)
    assert response.status_code == 422
    project = api.project(owner)
    url = f"/api/v1/projects/{project['id']}/retraining-policy"
    bad = api.client.put(
        url, content=b"{not json", headers={**owner, "content-type": "application/json"}
    )
    assert_problem(bad, 422)


def test_held_out_split_is_stable_and_grows(api: Api) -> None:
    owner = api.user("owner@example.org")
    pid = api.project(owner)["id"]
    ids = add_images(api, pid, 60)
    with api.app.state.sessionmaker() as session:
        assert service.held_out_image_ids(session, pid) == []  # nothing reviewed yet
    review(api, pid, ids[:30])
    with api.app.state.sessionmaker() as session:
        first = service.held_out_image_ids(session, pid)
        assert first == service.held_out_image_ids(session, pid)
        assert set(first) <= set(ids[:30]) and first
    review(api, pid, ids[30:])
    with api.app.state.sessionmaker() as session:
        second = service.held_out_image_ids(session, pid)
        assert set(first) <= set(second) and len(second) > len(first)
        # Training uses every image but the held-out ones.
        project = session.get(Project, pid)
        assert project is not None
        allowed = service.training_image_ids(session, project, None)
        assert allowed is not None and set(allowed) == set(ids) - set(second)
        assert service.training_image_ids(session, project, ids[:5]) == [
            i for i in ids[:5] if i not in second
        ]
    # The choice depends on the project and the content only, near the share asked for.
    shas = [hashlib.sha256(str(i).encode()).hexdigest() for i in range(2000)]
    chosen = [s for s in shas if service.is_held_out(7, s, 0.2)]
    assert 0.17 < len(chosen) / len(shas) < 0.23
    assert chosen == [s for s in shas if service.is_held_out(7, s, 0.2)]
    assert set(chosen) <= {s for s in shas if service.is_held_out(7, s, 0.3)}
    assert chosen != [s for s in shas if service.is_held_out(8, s, 0.2)]


def test_auto_trigger_enqueues_one_training_at_a_time(api: Api, queue: FakeQueue) -> None:
    owner = api.user("owner@example.org")
    pid = api.project(owner, grid_rows=1, grid_cols=4)["id"]
    url = f"/api/v1/projects/{pid}/retraining-policy"
    ids = add_images(api, pid, 4)
    trained_before(api, pid)
    assert (
        api.client.put(url, json={"mode": "auto", "min_new_cells": 6}, headers=owner).status_code
        == 200
    )
    assert put_cells(api, owner, ids[0], [1, 1, 0, 0])["trainings_started"] == {}
    assert queue.sent == []  # 4 < 6
    status = api.client.get(url, headers=owner).json()["next_training"]["kinds"][0]
    assert status["new_reviewed_cells"] == 4 and status["cells_needed"] == 2
    put_cells(api, owner, ids[0], [2, 1, 0, 0])  # the same cells again: still 4 distinct
    assert queue.sent == []
    # The save that starts the training says so; one training at a time per project.
    started = put_cells(api, owner, ids[1], [1, 1, 1, 1])["trainings_started"]
    assert [name for name, _ in queue.sent] == ["seagrass.train_seafeats"]
    # More labels while it is queued: no second training, of any kind.
    put_cells(api, owner, ids[2], [1, 1, 1, 1])
    put_cells(api, owner, ids[3], [3, 3, 3, 3])
    assert len(queue.sent) == 1
    with api.app.state.sessionmaker() as session:
        job = session.scalars(select(Job).where(Job.project_id == pid, Job.state == "queued")).one()
        assert started == {"seafeats": job.id}
    body = api.client.get(url, headers=owner).json()
    assert set(body["last_trigger"]["jobs"]) == {"seafeats"}
    assert body["next_training"]["running_job_id"] == job.id
    assert body["next_training"]["kinds"][0]["active_job_id"] == job.id
    assert all("is queued" in k["reason"] for k in body["next_training"]["kinds"])
    # Once finished, counting starts again from that training.
    finish_jobs(api, pid)
    kinds = api.client.get(url, headers=owner).json()["next_training"]["kinds"]
    # The 8 cells written after it was queued count towards the next one.
    assert kinds[0]["active_job_id"] is None and kinds[0]["new_reviewed_cells"] == 8
    assert kinds[0]["due"] is True and kinds[0]["reason"].startswith("due now")
    put_cells(api, owner, ids[3], [3, 3, 3, 0])
    assert [name for name, _ in queue.sent][1:] == ["seagrass.train_seafeats"]
    finish_jobs(api, pid)
    put_cells(api, owner, ids[3], [3, 3, 0, 0])  # seafeats counts afresh; seaclip is due
    assert [name for name, _ in queue.sent][2:] == ["seagrass.train_seaclip"]


def test_a_retraining_from_the_serving_model_is_a_short_fine_tune(
    api: Api, queue: FakeQueue, tmp_path: Path
) -> None:
    owner = api.user("owner@example.org")
    pid = api.project(owner, grid_rows=1, grid_cols=4)["id"]
    url = f"/api/v1/projects/{pid}/retraining-policy"
    ids = add_images(api, pid, 6)
    trained_before(api, pid, ("seafeats",))
    policy = {"mode": "auto", "min_new_cells": 4, "kinds": ["seafeats"]}
    assert api.client.put(url, json=policy, headers=owner).status_code == 200

    def retrain(image_id: int) -> dict[str, Any]:
        """The inputs of the training a review of ``image_id`` starts."""
        started = put_cells(api, owner, image_id, [1, 1, 2, 2])["trainings_started"]
        with api.app.state.sessionmaker() as session:
            job = session.get(Job, started["seafeats"])
            assert job is not None
            inputs = dict(job.inputs)
        finish_jobs(api, pid)
        return inputs

    # No serving model to continue from (Train's model was never promoted): the full
    # schedule, as the training starts afresh.
    inputs = retrain(ids[0])
    assert inputs["epochs"] == SEAFEATS_EPOCHS and inputs["freeze_encoder"] is False
    with api.app.state.sessionmaker() as session:
        store = api.app.state.storage
        version = add_model_version(session, store, tmp_path, pid, status="active")
        version.hyperparameters = {"backbone": "efficientnet_lite0"}
        session.commit()
    inputs = retrain(ids[1])
    assert inputs["epochs"] == SEAFEATS_FINETUNE_EPOCHS and inputs["init"] == "active"
    assert inputs["freeze_encoder"] is True
    assert inputs["patch_size"] == 64 and inputs["reviewed_weight"] == 5.0  # the job's
    # The policy's own settings win over the fine-tune's, one by one.
    for params, epochs, frozen in (
        ({"epochs": 7}, 7, True),
        ({"freeze_encoder": False}, SEAFEATS_FINETUNE_EPOCHS, False),
        ({"patch_size": 32}, SEAFEATS_FINETUNE_EPOCHS, True),
        ({"init": "imagenet"}, SEAFEATS_EPOCHS, False),  # from scratch: the full schedule
    ):
        saved = api.client.put(url, json={"train_params": {"seafeats": params}}, headers=owner)
        assert saved.status_code == 200, saved.text
        inputs = retrain(ids[len(queue.sent)])
        assert (inputs["epochs"], inputs["freeze_encoder"]) == (epochs, frozen)
        assert {**inputs, **params} == inputs


def test_frozen_or_manual_never_enqueues(api: Api, queue: FakeQueue) -> None:
    owner = api.user("owner@example.org")
    pid = api.project(owner, grid_rows=1, grid_cols=4)["id"]
    url = f"/api/v1/projects/{pid}/retraining-policy"
    ids = add_images(api, pid, 2)
    trained_before(api, pid)
    api.client.put(url, json={"mode": "manual"}, headers=owner)
    put_cells(api, owner, ids[0], [1, 1, 1, 1])
    api.client.put(url, json={"mode": "auto", "frozen": True, "min_new_cells": 1}, headers=owner)
    put_cells(api, owner, ids[1], [1, 1, 1, 1])
    response = api.client.put(
        f"/api/v1/images/{ids[0]}/label", json={"label": "Ferny"}, headers=owner
    )
    assert response.status_code == 200
    assert queue.sent == []
    body = api.client.get(url, headers=owner).json()
    assert body["next_training"]["due"] is False
    assert body["next_training"]["kinds"][0]["reason"].startswith("frozen")
    # Unfreezing evaluates at once: the first kind starts, the other waits for it.
    api.client.put(url, json={"frozen": False}, headers=owner)
    assert [name for name, _ in queue.sent] == ["seagrass.train_seafeats"]


def test_image_labels_threshold(api: Api, queue: FakeQueue) -> None:
    owner = api.user("owner@example.org")
    pid = api.project(owner)["id"]
    url = f"/api/v1/projects/{pid}/retraining-policy"
    ids = add_images(api, pid, 3)
    trained_before(api, pid)
    api.client.put(
        url, json={"mode": "auto", "min_new_image_labels": 3, "kinds": ["seafeats"]}, headers=owner
    )
    items = [{"image_id": i, "label": 1} for i in ids[:2]]
    api.client.post(f"/api/v1/projects/{pid}/image-labels", json={"items": items}, headers=owner)
    assert queue.sent == []
    api.client.put(f"/api/v1/images/{ids[2]}/label", json={"label": 2}, headers=owner)
    assert [name for name, _ in queue.sent] == ["seagrass.train_seafeats"]


def test_promotion_decision_with_margin() -> None:
    assert decide_promotion(0.80, 0.78, 1.0)[0] is True
    promote, reason = decide_promotion(0.785, 0.78, 1.0)
    assert promote is False and "+0.50 points" in reason
    assert decide_promotion(0.79, 0.78, 1.0)[0] is True  # exactly one point
    assert decide_promotion(0.70, 0.78, 0.0)[0] is False
    assert decide_promotion(0.70, 0.78, -10.0)[0] is True
    assert decide_promotion(0.9, None, 1.0) == (False, "no active model to compare with")


def test_scores_on_hand_made_grids() -> None:
    classes = ["Background", "Ferny", "Rounded"]
    truth = {1: {(0, 0): 0, (0, 1): 1, (1, 0): 1, (1, 1): 2}, 2: {(0, 0): 0, (0, 1): 0}}
    perfect = {1: np.array([[0, 1], [1, 2]]), 2: np.array([[0, 0], [9, 9]])}
    scores = service.score_predictions(truth, perfect, classes)
    assert scores["f1"] == 1.0 and scores["binary_f1"] == 1.0 and scores["cells"] == 6
    assert scores["cover_error"] == {"Background": 0.0, "Ferny": 0.0, "Rounded": 0.0}
    wrong = {1: np.array([[0, 0], [1, 2]]), 2: np.array([[0, 1], [0, 0]])}
    scores = service.score_predictions(truth, wrong, classes)
    assert scores["per_class"]["Rounded"]["f1"] == 1.0
    assert scores["per_class"]["Ferny"]["f1"] == pytest.approx(0.5)
    # Image 1: Ferny 25 % predicted vs 50 % true; image 2: 50 % vs 0 %: mean 37.5 points.
    assert scores["cover_error"]["Ferny"] == pytest.approx(37.5)
    assert scores["f1"] < 1.0 and 0.0 < scores["binary_f1"] < 1.0


def test_zip_import_labels_count_towards_automatic_retraining(api: Api, queue: FakeQueue) -> None:
    """Folder names are image labels: an import that brings enough of them starts the
    trainings, as label writes through the API do."""
    import io
    import zipfile

    from tests.app.helpers import jpeg_bytes

    owner = api.user("owner@example.org")
    pid = api.project(owner)["id"]
    url = f"/api/v1/projects/{pid}/retraining-policy"
    policy = {"mode": "auto", "min_new_image_labels": 3, "min_new_cells": 1000}
    trained_before(api, pid)
    assert api.client.put(url, json=policy, headers=owner).status_code == 200
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as archive:
        for i, label in enumerate(["Ferny", "Strappy", "Rounded", "Background"]):
            archive.writestr(f"Train/{label}/img_{i}.jpg", jpeg_bytes(64, 48, (i * 50, 90, 90)))
    response = api.client.post(
        f"/api/v1/projects/{pid}/imports",
        files={"file": ("survey.zip", buffer.getvalue(), "application/zip")},
        headers=owner,
    )
    assert response.status_code == 200, response.text
    assert [name for name, _ in queue.sent] == ["seagrass.train_seafeats"]
    trigger = api.client.get(url, headers=owner).json()["last_trigger"]
    assert "image labels" in trigger["reason"]


def test_candidate_advice_names_the_held_out_images_waiting_for_review(api: Api) -> None:
    """Without reviewed held-out images a new version cannot be scored: the advice says
    how many images are marked for scoring and names some of them."""
    owner = api.user("owner@example.org")
    pid = api.project(owner, grid_rows=1, grid_cols=4)["id"]
    add_images(api, pid, 12)
    with api.app.state.sessionmaker() as session:
        held = sorted(service.held_out_set(session, pid, 0.5))
        advice = service.held_out_advice(session, pid, 0.5)
        assert f"review 1 of the {len(held)} images marked for scoring" in advice
        assert "the review queue shows one first" in advice
        assert service.held_out_advice(session, pid, 0.0).startswith("no images are held out")
    for image_id in held:
        put_cells(api, owner, image_id, [1, 1, 1, 1])
    with api.app.state.sessionmaker() as session:
        assert "every image marked for scoring is reviewed" in service.held_out_advice(
            session, pid, 0.5
        )


def test_small_projects_set_aside_a_minimum_for_scoring(api: Api) -> None:
    """A share of a small project may hold out no image by chance: at least
    ``MIN_HELD_OUT_IMAGES`` are, the lowest-ranked, once there are four times as many;
    growing the project only adds images the share picks or newcomers of lower rank."""
    owner = api.user("owner@example.org")
    pid = api.project(owner)["id"]
    assert [service.held_out_minimum(n) for n in (0, 3, 4, 8, 11, 12, 500)] == [0, 0, 1, 2, 2, 3, 3]
    ids = add_images(api, pid, 3)
    with api.app.state.sessionmaker() as session:
        shas = {i: session.get(Image, i).sha256 for i in ids}  # type: ignore[union-attr]
        by_share = {i for i in ids if service.is_held_out(pid, shas[i], 0.01)}
        assert service.held_out_set(session, pid, 0.01) == by_share  # 3 photos: none more
        assert "too few photos" in service.held_out_advice(session, pid, 0.01) or by_share
    ids += add_images(api, pid, 13, start=3)
    with api.app.state.sessionmaker() as session:
        shas = {i: session.get(Image, i).sha256 for i in ids}  # type: ignore[union-attr]
        held = service.held_out_set(session, pid, 0.01)
        lowest = sorted(ids, key=lambda i: service.held_out_rank(pid, shas[i]))[:3]
        assert held == set(lowest) | {i for i in ids if service.is_held_out(pid, shas[i], 0.01)}
        assert len(held) >= 3
        assert service.held_out_set(session, pid, 0.0) == set()
        # Only the reviewed ones score, and training leaves all of them out.
        assert service.held_out_image_ids(session, pid, 0.01) == []
    review(api, pid, lowest[:1])
    with api.app.state.sessionmaker() as session:
        assert service.held_out_image_ids(session, pid, 0.01) == lowest[:1]
        project = session.get(Project, pid)
        assert project is not None
        service.update_policy(session, project, PolicyWrite(held_out_share=0.01), None)
        allowed = service.training_image_ids(session, project, None)
        assert allowed is not None and set(allowed) == set(ids) - held
