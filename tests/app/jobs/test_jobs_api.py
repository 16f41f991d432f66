"""The jobs API through HTTP on both databases, with the real embedded broker (message
files) but no worker: submission, listing with ETag, conflicts, cancel, retry, SSE,
hostile input, and a broker that is down."""

from __future__ import annotations

import base64
import json
import time

from app.config import Settings
from app.jobs.models import Job
from app.queue import get_queue_client
from tests.app.conftest import JobsEnv, assert_problem


def test_submit_queues_a_message_and_lists_with_etag(jobs_env: JobsEnv) -> None:
    client, owner = jobs_env.api.client, jobs_env.owner
    response = client.post(
        f"{jobs_env.base}/jobs",
        json={"kind": "pretrain_simclr", "params": {"epochs": 2}},
        headers=owner,
    )
    assert response.status_code == 202, response.text
    job = response.json()
    assert job["state"] == "queued" and job["kind"] == "pretrain_simclr"
    assert job["inputs"]["epochs"] == 2 and job["progress"] == 0.0
    # The task message is on the embedded broker, naming only the job id.
    messages = jobs_env.messages()
    assert len(messages) == 1 and messages[0].name.endswith(".train.msg")
    message = json.loads(messages[0].read_text())
    assert message["headers"]["task"] == "seagrass.pretrain_simclr"
    assert json.loads(base64.b64decode(message["body"]))[1] == {"job_id": job["id"]}

    listing = client.get(f"{jobs_env.base}/jobs", headers=owner)
    assert listing.status_code == 200
    assert [j["id"] for j in listing.json()["items"]] == [job["id"]]
    etag = listing.headers["etag"]
    again = client.get(f"{jobs_env.base}/jobs", headers={**owner, "If-None-Match": etag})
    assert again.status_code == 304 and again.headers["etag"] == etag
    # Any change of a job changes the ETag.
    client.post(f"{jobs_env.base}/jobs/{job['id']}/cancel", headers=owner)
    changed = client.get(f"{jobs_env.base}/jobs", headers={**owner, "If-None-Match": etag})
    assert changed.status_code == 200 and changed.headers["etag"] != etag
    assert changed.json()["items"][0]["state"] == "cancelled"

    filtered = client.get(f"{jobs_env.base}/jobs?state=queued", headers=owner)
    assert filtered.json()["items"] == []
    got = client.get(f"{jobs_env.base}/jobs/{job['id']}", headers=owner)
    assert got.status_code == 200 and got.json()["state"] == "cancelled"


def test_second_training_job_of_a_kind_is_refused_with_409(jobs_env: JobsEnv) -> None:
    client, owner = jobs_env.api.client, jobs_env.owner
    first = client.post(f"{jobs_env.base}/jobs", json={"kind": "train_seafeats"}, headers=owner)
    assert first.status_code == 202
    second = client.post(f"{jobs_env.base}/jobs", json={"kind": "train_seafeats"}, headers=owner)
    body = assert_problem(second, 409)
    assert "already queued" in body["detail"] and body["existing_job"]["id"] == first.json()["id"]
    # Another kind is fine, and once the first is cancelled the kind is free again.
    other = client.post(f"{jobs_env.base}/jobs", json={"kind": "train_seaclip"}, headers=owner)
    assert other.status_code == 202
    client.post(f"{jobs_env.base}/jobs/{first.json()['id']}/cancel", headers=owner)
    third = client.post(f"{jobs_env.base}/jobs", json={"kind": "train_seafeats"}, headers=owner)
    assert third.status_code == 202


def test_cancel_and_retry_rules(jobs_env: JobsEnv) -> None:
    client, owner = jobs_env.api.client, jobs_env.owner
    job = client.post(
        f"{jobs_env.base}/jobs", json={"kind": "pretrain_simclr"}, headers=owner
    ).json()
    assert_problem(client.post(f"{jobs_env.base}/jobs/{job['id']}/retry", headers=owner), 409)
    cancelled = client.post(f"{jobs_env.base}/jobs/{job['id']}/cancel", headers=owner)
    assert cancelled.json()["state"] == "cancelled"
    assert_problem(client.post(f"{jobs_env.base}/jobs/{job['id']}/cancel", headers=owner), 409)
    retried = client.post(f"{jobs_env.base}/jobs/{job['id']}/retry", headers=owner)
    assert retried.status_code == 202
    assert retried.json()["retry_of"] == job["id"] and retried.json()["inputs"] == job["inputs"]
    # A running job is only flagged; the worker stops it at its next batch.
    with jobs_env.api.app.state.sessionmaker() as session:
        row = session.get(Job, retried.json()["id"])
        assert row is not None
        row.state = "running"
        session.commit()
    flagged = client.post(f"{jobs_env.base}/jobs/{retried.json()['id']}/cancel", headers=owner)
    assert flagged.json()["state"] == "running" and flagged.json()["cancel_requested"] is True


def test_hostile_and_invalid_submissions(jobs_env: JobsEnv) -> None:
    api, owner = jobs_env.api, jobs_env.owner
    client, url = api.client, f"{jobs_env.base}/jobs"
    assert_problem(client.post(url, json={"kind": "rm -rf"}, headers=owner), 422)
    assert_problem(client.post(url, json={"kind": "predict", "extra": 1}, headers=owner), 422)
    body = assert_problem(
        client.post(
            url, json={"kind": "train_seafeats", "params": {"epochs": 10**9}}, headers=owner
        ),
        422,
    )
    assert "params.epochs" in body["detail"]
    body = assert_problem(
        client.post(url, json={"kind": "train_seafeats", "params": {"bogus": 1}}, headers=owner),
        422,
    )
    assert "bogus" in body["detail"]
    assert_problem(
        client.post(
            url,
            json={"kind": "train_seafeats", "params": {"init": "../../etc/passwd"}},
            headers=owner,
        ),
        422,
    )
    assert_problem(
        client.post(
            url, json={"kind": "train_seaclip", "params": {"init": "model:99999"}}, headers=owner
        ),
        404,
    )
    assert_problem(
        client.post(url, json={"kind": "export", "params": {"format": "exe"}}, headers=owner), 422
    )
    # Image ids of another project, or that do not exist.
    other = api.project(owner, name="Other")
    with api.app.state.sessionmaker() as session:
        from tests.support.factories import make_project

        foreign = make_project(
            session, api.app.state.storage, jobs_env.broker_dir.parent, images=1, seed=3
        )
    del other
    body = assert_problem(
        client.post(
            url,
            json={"kind": "pretrain_simclr", "params": {"image_ids": foreign.image_ids}},
            headers=owner,
        ),
        404,
    )
    assert "not images of this project" in body["detail"]
    # Predict without an active model says how to get one.
    body = assert_problem(client.post(url, json={"kind": "predict"}, headers=owner), 422)
    assert "no active model" in body["detail"]
    assert_problem(
        client.post(
            url, content=b"\x00\xff", headers={**owner, "Content-Type": "application/json"}
        ),
        422,
    )
    # Ids that are not ours or do not exist answer 404; SQL-looking filters are just values.
    assert_problem(client.get(f"{url}/999999", headers=owner), 404)
    assert_problem(client.get(f"{url}?state=queued'%20OR%201=1--", headers=owner), 422)
    assert_problem(client.get(f"{url}?limit=0", headers=owner), 422)
    assert_problem(client.get(f"{url}/events?timeout=-1", headers=owner), 422)
    assert jobs_env.messages() == []


def test_roles_and_membership(jobs_env: JobsEnv) -> None:
    api = jobs_env.api
    client, url = api.client, f"{jobs_env.base}/jobs"
    job = client.post(url, json={"kind": "pretrain_simclr"}, headers=jobs_env.owner).json()
    stranger = api.user("stranger@example.org")
    assert_problem(client.get(url, headers=stranger), 404)
    assert_problem(client.get(f"{url}/{job['id']}", headers=stranger), 404)
    assert_problem(client.post(f"{url}/{job['id']}/cancel", headers=stranger), 404)
    viewer = api.user("viewer@example.org")
    api.add_member(jobs_env.owner, jobs_env.survey.project_id, "viewer@example.org", "viewer")
    assert client.get(url, headers=viewer).status_code == 200
    assert_problem(client.post(url, json={"kind": "pretrain_simclr"}, headers=viewer), 403)
    assert_problem(client.post(f"{url}/{job['id']}/cancel", headers=viewer), 403)
    assert_problem(client.get(url), 401)


def test_broker_down_answers_503_fast_and_reads_still_work(jobs_env: JobsEnv) -> None:
    api, owner = jobs_env.api, jobs_env.owner
    api.app.state.queue = get_queue_client(
        Settings(broker_url="redis://127.0.0.1:1/0", broker_connect_timeout_s=1.0)
    )
    started = time.monotonic()
    response = api.client.post(
        f"{jobs_env.base}/jobs", json={"kind": "pretrain_simclr"}, headers=owner
    )
    elapsed = time.monotonic() - started
    body = assert_problem(response, 503)
    assert "not reachable" in body["detail"] and "SEAGRASS_BROKER_URL" in body["detail"]
    assert response.headers["Retry-After"] == "5"
    assert elapsed < 3.0
    listing = api.client.get(f"{jobs_env.base}/jobs", headers=owner)
    assert listing.status_code == 200
    (job,) = listing.json()["items"]
    # The job is recorded as failed with the reason, and its training slot is free.
    assert job["state"] == "failed" and "not queued" in job["error"]
    with api.app.state.sessionmaker() as session:
        row = session.get(Job, job["id"])
        assert row is not None and row.exclusive_key is None


def test_events_stream_sends_job_changes(jobs_env: JobsEnv) -> None:
    client, owner = jobs_env.api.client, jobs_env.owner
    job = client.post(
        f"{jobs_env.base}/jobs", json={"kind": "pretrain_simclr"}, headers=owner
    ).json()
    with client.stream(
        "GET", f"{jobs_env.base}/jobs/events?timeout=1.5", headers=owner
    ) as response:
        assert response.status_code == 200
        assert response.headers["content-type"].startswith("text/event-stream")
        text = "".join(response.iter_text())
    events = [block for block in text.split("\n\n") if block.startswith("id:")]
    assert events, text
    lines = dict(line.split(": ", 1) for line in events[0].splitlines())
    assert lines["event"] == "job"
    data = json.loads(lines["data"])
    assert data["id"] == job["id"] and data["state"] == "queued"
    assert text.startswith("retry: 2000")


def test_export_job_file_download(jobs_env: JobsEnv) -> None:
    api, owner = jobs_env.api, jobs_env.owner
    job = api.client.post(
        f"{jobs_env.base}/jobs",
        json={"kind": "export", "params": {"format": "cells"}},
        headers=owner,
    ).json()
    assert_problem(api.client.get(f"{jobs_env.base}/jobs/{job['id']}/file", headers=owner), 409)
    stored = api.app.state.storage.put_bytes(b"image,row,col\n")
    with api.app.state.sessionmaker() as session:
        row = session.get(Job, job["id"])
        assert row is not None
        row.state = "succeeded"
        row.result = {
            "file_key": stored.key,
            "filename": 'cells".csv',
            "media_type": "text/csv",
        }
        session.commit()
    got = api.client.get(f"{jobs_env.base}/jobs/{job['id']}/file", headers=owner)
    assert got.status_code == 200 and got.content == b"image,row,col\n"
    assert got.headers["content-type"].startswith("text/csv")
    assert got.headers["content-disposition"] == 'attachment; filename="cells.csv"'
    assert_problem(api.client.get(f"{jobs_env.base}/jobs/999999/file", headers=owner), 404)
