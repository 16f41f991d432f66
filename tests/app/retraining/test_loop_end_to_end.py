"""The human-in-the-loop cycle through the HTTP API with a real worker process on the
embedded broker: upload 30 tagged synthetic images, CLIP pseudo-labels (tiny CLIP),
train SeaFeats and SeaCLIP, predictions, correct cells on a few images, automatic
retraining, held-out scores next to the active model, promotion, refreshed predictions."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from app.auth import service as auth_service
from app.config import Settings
from app.flows import retrain_trigger
from app.main import create_app
from app.retraining import service as retraining
from ml.labels import read_cell_label_rows
from ml.synthetic import make_survey
from tests.app.helpers import multipart, multipart_headers
from tests.worker.conftest import make_stack

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]

ROWS, COLS = 2, 3
CLASSES = ["Background", "Ferny", "Rounded", "Strappy"]
TRAIN = {"epochs": 2, "patch_size": 32, "batch_size": 8}
FINISHED = ("succeeded", "failed", "cancelled")


def wait(client: TestClient, url: str, headers: dict[str, str], done: Any, timeout_s: float) -> Any:
    deadline = time.monotonic() + timeout_s
    while True:
        body = client.get(url, headers=headers).json()
        if done(body):
            return body
        assert time.monotonic() < deadline, f"timed out waiting on {url}: {body}"
        time.sleep(0.2)


def test_correct_retrain_promote_refresh(
    tmp_path: Path, tiny_clip: tuple[Path, Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    stack = make_stack(tmp_path / "stack", "", tiny_clip)
    app = create_app(
        Settings(database_url=stack.database_url, storage_dir=stack.storage_dir, secret_key="k")
    )
    app.state.queue = stack.queue
    # Label writes run the trigger in this process: send to the same embedded broker.
    monkeypatch.setattr(retrain_trigger, "default_queue", lambda settings: stack.queue)
    with app.state.sessionmaker() as session:
        user = auth_service.create_user(
            session, "loop@example.org", "pw-pw-pw-pw", may_create_projects=True
        )
        _, token = auth_service.create_api_token(session, user, "t")
        session.commit()
    owner = {"Authorization": f"Bearer {token}"}
    worker = stack.worker("loop").wait_ready()
    try:
        with TestClient(app) as client:
            _loop(client, owner, tmp_path, worker)
    finally:
        worker.discard()


def _loop(client: TestClient, owner: dict[str, str], tmp_path: Path, worker: Any) -> None:
    started = time.monotonic()
    project = client.post(
        "/api/v1/projects",
        json={"name": "Loop", "grid_rows": ROWS, "grid_cols": COLS},
        headers=owner,
    ).json()
    pid = project["id"]
    base = f"/api/v1/projects/{pid}"

    # 30 tagged images, uploaded in three requests.
    survey = make_survey(
        tmp_path / "survey", images=30, seed=3, rows=ROWS, cols=COLS, cell_size=(32, 24)
    )
    truth_by_key: dict[str, dict[tuple[int, int], int]] = {}
    for cell in read_cell_label_rows(survey.cells_csv):
        truth_by_key.setdefault(cell.image, {})[(cell.row, cell.col)] = CLASSES.index(cell.label)
    ids: dict[str, int] = {}
    shas: dict[int, str] = {}
    keys = list(survey.image_keys)
    for chunk in (keys[:10], keys[10:20], keys[20:]):
        parts = [("files", k.replace("/", "_"), (survey.root / k).read_bytes()) for k in chunk]
        response = client.post(
            f"{base}/images", content=multipart(parts), headers=multipart_headers(owner)
        )
        assert response.status_code == 200, response.text
        for key, outcome in zip(chunk, response.json()["files"], strict=True):
            assert outcome["status"] == "stored", outcome
            ids[key] = outcome["image_id"]
            shas[outcome["image_id"]] = outcome["sha256"]
    items = [{"image_id": ids[k], "label": k.split("/")[0]} for k in keys]
    assert (
        client.post(f"{base}/image-labels", json={"items": items}, headers=owner).status_code == 200
    )

    def run(kind: str, params: dict[str, Any]) -> dict[str, Any]:
        response = client.post(f"{base}/jobs", json={"kind": kind, "params": params}, headers=owner)
        assert response.status_code == 202, response.text
        return response.json()

    def finish(job_id: int, timeout_s: float = 90) -> dict[str, Any]:
        job = wait(
            client, f"{base}/jobs/{job_id}", owner, lambda j: j["state"] in FINISHED, timeout_s
        )
        assert job["state"] == "succeeded", (
            f"{job['kind']}: {job['error']}\n{worker.text()[-3000:]}"
        )
        return job

    def version(version_id: int) -> dict[str, Any]:
        return client.get(f"{base}/models/{version_id}", headers=owner).json()

    def evaluated(version_id: int) -> dict[str, Any]:
        body = wait(
            client,
            f"{base}/models/{version_id}",
            owner,
            lambda v: "held_out_eval" in v["metrics"],
            60,
        )
        return body

    # Pseudo-labels once, then both models; the first becomes active and predicts all.
    pseudo = finish(run("pseudo_label", {"patch_size": 32})["id"])
    assert pseudo["result"]["cells"] == 30 * ROWS * COLS
    sf_job = run("train_seafeats", {**TRAIN, "init": "random"})
    sc_job = run("train_seaclip", TRAIN)
    sf1 = finish(sf_job["id"])["result"]["model_version_id"]
    sc_result = finish(sc_job["id"])["result"]
    sc1 = sc_result["model_version_id"]
    first_predict = wait(
        client,
        f"{base}/jobs/{sf_job['id']}",
        owner,
        lambda j: "predict_job_ids" in (j["result"] or {}),
        30,
    )["result"]["predict_job_ids"][0]
    assert finish(first_predict)["result"]["predicted"] == 30
    assert version(sf1)["status"] == "active"
    # The first SeaCLIP model becomes active too: the two serve together as an ensemble.
    sc1_eval = evaluated(sc1)
    assert sc1_eval["status"] == "active"
    assert sc1_eval["metrics"]["held_out_eval"]["first_model"] is True
    serving_now = client.get(base, headers=owner).json()["serving"]
    assert serving_now["member_ids"] == [sf1, sc1] and serving_now["kind"] == "ensemble"
    assert version(sc1)["hyperparameters"]["pseudo_label_job_id"] == pseudo["id"]

    # Auto policy: half the reviewed images held out, retrain after 8 corrected images.
    share = 0.5
    held_keys = [k for k in keys if retraining.is_held_out(pid, shas[ids[k]], share)][:4]
    train_keys = [k for k in keys if not retraining.is_held_out(pid, shas[ids[k]], share)][:4]
    assert len(held_keys) == 4 and len(train_keys) == 4
    corrected = held_keys + train_keys
    policy = client.put(
        f"{base}/retraining-policy",
        json={
            "mode": "auto",
            "min_new_cells": len(corrected) * ROWS * COLS,
            "min_new_reviewed_images": len(corrected),
            "held_out_share": share,
            # Any retrained model wins here, so the refresh is seen; the margin rule
            # itself is tested on hand-made scores.
            "promote_margin_f1_points": -100,
            # The default init, "active": each kind fine-tunes its active version.
            "train_params": {"seafeats": TRAIN, "seaclip": TRAIN},
        },
        headers=owner,
    ).json()
    assert policy["next_training"]["due"] is False
    assert policy["next_training"]["kinds"][0]["cells_needed"] == len(corrected) * ROWS * COLS

    for key in corrected:
        image_id = ids[key]
        current = client.get(f"/api/v1/images/{image_id}/cells", headers=owner).json()
        cells = [{"row": r, "col": c, "label": lab} for (r, c), lab in truth_by_key[key].items()]
        response = client.put(
            f"/api/v1/images/{image_id}/cells",
            json={"base_version": current["version"], "cells": cells},
            headers=owner,
        )
        assert response.status_code == 200, response.text
    policy = client.get(f"{base}/retraining-policy", headers=owner).json()
    assert policy["held_out"]["image_ids"] == sorted(ids[k] for k in held_keys)
    # One training at a time: SeaFeats first; SeaCLIP starts by itself once it succeeded.
    assert list(policy["last_trigger"]["jobs"]) == ["seafeats"]
    triggered = {"seafeats": policy["last_trigger"]["jobs"]["seafeats"]}
    sf2 = finish(triggered["seafeats"])["result"]["model_version_id"]
    policy = wait(
        client,
        f"{base}/retraining-policy",
        owner,
        lambda p: "seaclip" in p["last_trigger"]["jobs"],
        60,
    )
    triggered["seaclip"] = policy["last_trigger"]["jobs"]["seaclip"]
    sc2 = finish(triggered["seaclip"])["result"]["model_version_id"]

    assert version(sf2)["parent_id"] == sf1
    assert version(sf2)["hyperparameters"]["init"] == f"model version {sf1}"
    assert version(sc2)["parent_id"] == sc1
    assert version(sc2)["hyperparameters"]["init"] == f"model version {sc1}"
    held_ids = {ids[k] for k in held_keys}
    # Every image set aside for scoring stays out of training, reviewed or not (at this
    # share the project is past the minimum, so the share alone sets them aside).
    marked = {ids[k] for k in keys if retraining.is_held_out(pid, shas[ids[k]], share)}
    assert held_ids <= marked and len(marked) >= 3
    for new, job_id in ((sf2, triggered["seafeats"]), (sc2, triggered["seaclip"])):
        body = evaluated(new)
        trained_on = {row[0] for row in body["training_set"]["images"]}
        assert trained_on == set(ids.values()) - marked
        assert body["training_set"]["num_reviewed_cells"] == len(train_keys) * ROWS * COLS
        result = body["metrics"]["held_out_eval"]
        # Scored on the held-out images neither model learnt from: the first models
        # trained under the default share, which set fewer images aside than 0.5.
        parent = sf1 if new == sf2 else sc1
        seen = {row[0] for row in version(parent)["training_set"]["images"]} | trained_on
        unseen = held_ids - seen
        assert result["trained_on_held_out"] == sorted(held_ids & seen) and unseen
        assert result["held_out_images"] == 4
        assert result["held_out_cells"] == len(unseen) * ROWS * COLS
        for side in ("candidate", "active"):
            scores = result[side]
            assert 0.0 <= scores["f1"] <= 1.0 and 0.0 <= scores["binary_f1"] <= 1.0
            assert set(scores["per_class"]) == set(CLASSES) and set(scores["cover_error"]) == set(
                CLASSES
            )
        assert result["candidate"]["model_version_id"] == new
        assert result["decision"] == "promoted", result
        assert body["status"] == "active"
        trained = wait(
            client,
            f"{base}/jobs/{job_id}",
            owner,
            lambda j: "predict_job_ids" in (j["result"] or {}),
            60,
        )
        refresh = [finish(i)["result"] for i in trained["result"]["predict_job_ids"]]
        assert {r["model_version_id"]: r["predicted"] for r in refresh}[new] == 30
    # Each was compared with the active version of its own kind.
    assert version(sc2)["metrics"]["held_out_eval"]["active"]["model_version_id"] == sc1
    assert version(sf2)["metrics"]["held_out_eval"]["active"]["model_version_id"] == sf1
    active = client.get(f"{base}/models?status=active", headers=owner).json()
    assert {v["id"] for v in active} == {sf2, sc2}
    # Unreviewed images are shown with the newest active model's predictions.
    unreviewed = ids[next(k for k in keys if k not in corrected)]
    predictions = client.get(f"{base}/images/{unreviewed}/predictions", headers=owner).json()
    assert sc2 in {p["model_version_id"] for p in predictions}
    after = client.get(f"{base}/retraining-policy", headers=owner).json()["next_training"]
    assert (
        after["due"] is False and after["kinds"][0]["last_training_job_id"] == triggered["seafeats"]
    )
    print(f"loop took {time.monotonic() - started:.1f} s")
