"""Model registry on both databases: promote, roll back, ensembles, deletion that keeps
shared files, and the upload hook that queues predictions once a model is active."""

from __future__ import annotations

from pathlib import Path

import pytest

from app.flows.predicting import on_images_uploaded
from app.modelversions import service as registry
from app.modelversions.models import ModelVersion
from tests.app.conftest import JobsEnv, assert_problem
from tests.support.factories import add_model_version


def test_promote_rollback_and_delete(jobs_env: JobsEnv, tmp_path: Path) -> None:
    api, owner = jobs_env.api, jobs_env.owner
    pid = jobs_env.survey.project_id
    store = api.app.state.storage
    with api.app.state.sessionmaker() as session:
        first = add_model_version(session, store, tmp_path, pid, seed=1)
        second = add_model_version(session, store, tmp_path, pid, seed=2)
        ids = first.id, second.id
    base = f"{jobs_env.base}/models"
    assert [v["id"] for v in api.client.get(base, headers=owner).json()] == [ids[1], ids[0]]
    assert api.client.post(f"{base}/{ids[0]}/promote", headers=owner).json()["status"] == "active"
    promoted = api.client.post(f"{base}/{ids[1]}/promote", headers=owner).json()
    assert promoted["status"] == "active" and promoted["promoted_by"] is not None
    statuses = {v["id"]: v["status"] for v in api.client.get(base, headers=owner).json()}
    assert statuses == {ids[0]: "retired", ids[1]: "active"}
    rolled = api.client.post(f"{base}/rollback", json={"kind": "seafeats"}, headers=owner).json()
    assert rolled["id"] == ids[0] and rolled["status"] == "active"
    assert_problem(
        api.client.post(f"{base}/rollback", json={"kind": "seaclip"}, headers=owner), 409
    )
    assert_problem(api.client.delete(f"{base}/{ids[0]}", headers=owner), 409)  # active
    detail = api.client.get(f"{base}/{ids[1]}", headers=owner).json()
    assert "training_set" in detail and detail["file_sha256"]
    # Roles: an annotator may not promote; strangers see nothing.
    api.user("ann@example.org")
    api.add_member(owner, pid, "ann@example.org", "annotator")
    annotator = api.user("ann2@example.org")
    api.add_member(owner, pid, "ann2@example.org", "annotator")
    assert_problem(api.client.post(f"{base}/{ids[1]}/promote", headers=annotator), 403)
    stranger = api.user("x@example.org")
    assert_problem(api.client.get(f"{base}/{ids[1]}", headers=stranger), 404)
    assert_problem(api.client.get(f"{base}/999999", headers=owner), 404)
    assert_problem(api.client.post(f"{base}/rollback", json={"kind": "../x"}, headers=owner), 422)


def test_deleting_keeps_files_still_in_use(jobs_env: JobsEnv, tmp_path: Path) -> None:
    api, owner = jobs_env.api, jobs_env.owner
    pid = jobs_env.survey.project_id
    store = api.app.state.storage
    with api.app.state.sessionmaker() as session:
        version = add_model_version(session, store, tmp_path, pid, seed=1)
        twin = ModelVersion(
            project_id=pid,
            kind="seafeats",
            file_key=version.file_key,
            file_sha256=version.file_sha256,
            classes=list(version.classes),
        )
        other = add_model_version(session, store, tmp_path, pid, kind="seaclip", seed=3)
        session.add(twin)
        session.commit()
        key, twin_id, other_id, version_id = version.file_key, twin.id, other.id, version.id
    base = f"{jobs_env.base}/models"
    ensemble = api.client.post(
        f"{base}/ensemble", json={"component_ids": [version_id, other_id]}, headers=owner
    )
    assert ensemble.status_code == 201 and ensemble.json()["kind"] == "ensemble"
    assert_problem(
        api.client.post(
            f"{base}/ensemble", json={"component_ids": [version_id, version_id]}, headers=owner
        ),
        422,
    )
    # A member of an ensemble cannot go while the ensemble is there.
    assert_problem(api.client.delete(f"{base}/{version_id}", headers=owner), 409)
    assert api.client.delete(f"{base}/{ensemble.json()['id']}", headers=owner).status_code == 204
    assert api.client.delete(f"{base}/{version_id}", headers=owner).status_code == 204
    assert store.exists(key)  # the twin still names the file
    assert api.client.delete(f"{base}/{twin_id}", headers=owner).status_code == 204
    assert not store.exists(key)


def test_upload_hook_queues_prediction_only_with_an_active_model(
    jobs_env: JobsEnv, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import app.queue as queue_module

    api = jobs_env.api
    pid, image_ids = jobs_env.survey.project_id, jobs_env.survey.image_ids
    monkeypatch.setattr(queue_module, "get_queue_client", lambda settings=None: api.app.state.queue)
    with api.app.state.sessionmaker() as session:
        assert on_images_uploaded(session, pid, image_ids, None, api.app.state.settings) == []
        version = add_model_version(session, api.app.state.storage, tmp_path, pid)
        registry.promote(session, version, None)
        (job_id,) = on_images_uploaded(session, pid, image_ids, None, api.app.state.settings)
    job = api.client.get(f"{jobs_env.base}/jobs/{job_id}", headers=jobs_env.owner).json()
    assert job["kind"] == "predict" and job["inputs"]["image_ids"] == image_ids
    assert job["inputs"]["model_version_id"] == version.id
    assert len(jobs_env.messages()) == 1


def test_uploading_into_a_project_with_an_active_model_queues_their_prediction(
    jobs_env: JobsEnv, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import app.queue as queue_module
    from tests.app.helpers import jpeg_bytes, multipart, multipart_headers

    api = jobs_env.api
    pid = jobs_env.survey.project_id
    monkeypatch.setattr(queue_module, "get_queue_client", lambda settings=None: api.app.state.queue)
    with api.app.state.sessionmaker() as session:
        registry.promote(
            session, add_model_version(session, api.app.state.storage, tmp_path, pid), None
        )
    body = multipart([("files", "new.jpg", jpeg_bytes(64, 48))])
    response = api.client.post(
        f"{jobs_env.base}/images", content=body, headers=multipart_headers(jobs_env.owner)
    )
    assert response.status_code == 200, response.text
    (stored,) = [f["image_id"] for f in response.json()["files"] if f["status"] == "stored"]
    jobs = api.client.get(f"{jobs_env.base}/jobs?kind=predict", headers=jobs_env.owner).json()[
        "items"
    ]
    assert [job["inputs"]["image_ids"] for job in jobs] == [[stored]]
