"""Batch prediction jobs end to end on both databases: submit (stored ids, or uploaded
files), a real worker process on the embedded broker, status, results, expiry."""

from __future__ import annotations

import datetime as dt
from pathlib import Path
from typing import Any

import numpy as np

from app.config import Settings
from app.jobs.models import Job
from app.modelversions.models import ModelVersion
from app.queue import get_queue_client
from tests.app.conftest import Api, assert_problem
from tests.app.helpers import jpeg_bytes, multipart, multipart_headers
from tests.app.inference.conftest import InferEnv, make_env
from tests.support.worker import WorkerProcess, wait_for, worker_env

FINISHED = ("succeeded", "failed", "cancelled")


def upload(env: InferEnv, files: list[tuple[str, bytes]]) -> list[int]:
    response = env.api.client.post(
        f"/api/v1/projects/{env.project_id}/images",
        content=multipart([("files", name, data) for name, data in files]),
        headers=multipart_headers(env.owner),
    )
    assert response.status_code == 200, response.text
    return [f["image_id"] for f in response.json()["files"]]


def submit(env: InferEnv, headers: dict[str, str] | None = None, **body: Any) -> Any:
    return env.api.client.post(
        "/api/v1/predict/jobs",
        json={"project_id": env.project_id, **body},
        headers=env.owner if headers is None else headers,
    )


def test_batch_jobs_end_to_end(
    api: Api, bundle_files: dict[str, bytes], settings: Any, tmp_path: Path, sample_bytes: bytes
) -> None:
    env = make_env(api, bundle_files, predict_rate_per_minute=0)
    broker_dir = tmp_path / "broker"
    api.app.state.queue = get_queue_client(Settings(broker_url="", broker_dir=broker_dir))
    ids = upload(env, [("sample.jpg", sample_bytes), ("small.jpg", jpeg_bytes(80, 60))])

    response = submit(env, image_ids=ids)
    assert response.status_code == 202, response.text
    job = response.json()
    assert job["state"] == "queued" and job["image_ids"] == sorted(ids)
    assert job["results_url"] == f"/api/v1/predict/jobs/{job['id']}/results"
    with api.app.state.sessionmaker() as session:
        # Both kinds are active: the job predicts with an ensemble version over them.
        version = session.get(ModelVersion, job["model_version_id"])
        assert version is not None and version.kind == "ensemble"
        assert version.components == [env.versions["seafeats"], env.versions["seaclip"]]
    # Submitting again reuses that ensemble version.
    again = submit(env, image_ids=ids[:1]).json()
    assert again["model_version_id"] == job["model_version_id"]
    assert (
        "poll"
        in assert_problem(api.client.get(job["results_url"], headers=env.owner), 409)["detail"]
    )

    # Uploaded files: stored in the project first, then predicted.
    response = api.client.post(
        "/api/v1/predict/jobs",
        params={"project_id": env.project_id, "model_version_id": env.versions["seafeats"]},
        content=multipart(
            [("files", "new.jpg", jpeg_bytes(96, 64, (200, 10, 10))), ("files", "junk.txt", b"hi")]
        ),
        headers=multipart_headers(env.owner),
    )
    assert response.status_code == 202, response.text
    uploaded = response.json()
    assert [u["status"] for u in uploaded["uploads"]] == ["stored", "rejected"]
    assert uploaded["model_version_id"] == env.versions["seafeats"]

    worker = WorkerProcess(
        worker_env(settings.database_url, settings.storage_dir, "", broker_dir),
        tmp_path / "worker.log",
    ).wait_ready()
    try:
        factory = api.app.state.sessionmaker
        for job_id in (job["id"], again["id"], uploaded["id"]):
            done = wait_for(factory, job_id, lambda j: j.state in FINISHED, 120, worker=worker)
            assert done.state == "succeeded", (done.error, worker.text()[-3000:])
    finally:
        worker.discard()

    status = api.client.get(f"/api/v1/predict/jobs/{job['id']}", headers=env.owner).json()
    assert status["state"] == "succeeded" and status["results_expire_at"] is not None
    results = api.client.get(job["results_url"], headers=env.owner)
    assert results.status_code == 200, results.text
    body = results.json()
    assert [item["image_id"] for item in body["items"]] == sorted(ids)
    assert body["missing"] == [] and body["failed"] == []
    sample = body["items"][0]
    assert (sample["width"], sample["height"], sample["rows"], sample["cols"]) == (904, 470, 5, 8)
    assert len(sample["patches"]) == 40
    assert sum(p["w"] * p["h"] for p in sample["patches"]) == 904 * 470
    # The worker's ensemble gives what the synchronous endpoint gives.
    sync = api.client.post(
        "/api/v1/predict",
        params={"project_id": env.project_id},
        content=multipart([("file", "sample.jpg", sample_bytes)]),
        headers=multipart_headers(env.owner),
    ).json()
    np.testing.assert_allclose(
        [p["probs"] for p in sample["patches"]], [p["probs"] for p in sync["patches"]], atol=2e-3
    )
    new = api.client.get(uploaded["results_url"], headers=env.owner).json()
    assert [item["image"] for item in new["items"]] == ["new.jpg"]
    assert new["uploads"][1]["status"] == "rejected"

    # Someone else sees none of it.
    stranger = api.user("stranger@example.org")
    assert_problem(api.client.get(f"/api/v1/predict/jobs/{job['id']}", headers=stranger), 404)
    assert_problem(api.client.get(job["results_url"], headers=stranger), 404)
    assert_problem(api.client.get("/api/v1/predict/jobs/99999", headers=env.owner), 404)

    # Results expire.
    with api.app.state.sessionmaker() as session:
        row = session.get(Job, job["id"])
        assert row is not None and row.finished_at is not None
        row.finished_at = row.finished_at - dt.timedelta(
            seconds=env.state.settings.predict_results_ttl_s + 1
        )
        session.commit()
    assert (
        "expired"
        in assert_problem(api.client.get(job["results_url"], headers=env.owner), 410)["detail"]
    )


def test_batch_hostile_input(api: Api, bundle_files: dict[str, bytes], tmp_path: Path) -> None:
    env = make_env(api, bundle_files, predict_rate_per_minute=0, predict_batch_max_images=3)
    api.app.state.queue = get_queue_client(Settings(broker_url="", broker_dir=tmp_path / "broker"))
    [image] = upload(env, [("a.jpg", jpeg_bytes(80, 60))])
    client = api.client
    assert "not found" in assert_problem(submit(env, image_ids=[image, 777_777]), 404)["detail"]
    assert_problem(submit(env, image_ids=[]), 422)
    assert_problem(submit(env, image_ids=[2**40]), 422)
    assert_problem(submit(env, image_ids=[1, 2, 3, 4]), 413)
    assert_problem(submit(env, image_ids=[image], model_version_id=424242), 404)
    assert_problem(submit(env, image_ids=[image], extra=1), 422)
    bad_json = client.post(
        "/api/v1/predict/jobs",
        content=b"{not json",
        headers={**env.owner, "Content-Type": "application/json"},
    )
    assert_problem(bad_json, 422)
    wrong = client.post(
        "/api/v1/predict/jobs",
        content=b"x",
        headers={**env.owner, "Content-Type": "text/plain"},
    )
    assert_problem(wrong, 415)
    no_project = client.post(
        "/api/v1/predict/jobs",
        content=multipart([("files", "a.jpg", jpeg_bytes())]),
        headers=multipart_headers(env.owner),
    )
    assert "project_id" in assert_problem(no_project, 422)["detail"]
    only_junk = client.post(
        "/api/v1/predict/jobs",
        params={"project_id": env.project_id},
        content=multipart([("files", "junk.txt", b"hello")]),
        headers=multipart_headers(env.owner),
    )
    assert assert_problem(only_junk, 422)["files"][0]["status"] == "rejected"
    stranger = api.user("stranger@example.org")
    assert_problem(submit(env, headers=stranger, image_ids=[image]), 404)
    env.api.add_member(env.owner, env.project_id, "stranger@example.org", "viewer")
    assert_problem(submit(env, headers=stranger, image_ids=[image]), 403)
    assert_problem(client.post("/api/v1/predict/jobs", json={"project_id": 1}), 401)
    # A project without an active model cannot run a default batch.
    other = api.project(env.owner, name="Bare")
    response = client.post(
        "/api/v1/predict/jobs",
        json={"project_id": other["id"], "image_ids": [image]},
        headers=env.owner,
    )
    assert_problem(response, 404)  # the image is not in that project
    assert "not found" in response.json()["detail"]
