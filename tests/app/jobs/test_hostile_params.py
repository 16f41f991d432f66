"""Hostile job parameters through HTTP on both databases: oversized and unknown keys
answer 422 naming the field and its bound, too-large bodies 413, references to another
project's things 404, and job lists and event streams echo only a bounded summary of a
job's inputs, whatever a job row holds."""

from __future__ import annotations

import json
from collections.abc import Iterator
from typing import Any

import pytest
from fastapi.testclient import TestClient

from app.config import Settings
from app.jobs.models import Job
from app.jobs.params import MAX_IMAGE_IDS
from app.jobs.schemas import ECHO_CHARS, ECHO_ITEMS
from app.main import create_app
from app.modelversions.models import ModelVersion
from app.projects.models import DEFAULT_CLASSES, Project
from app.queue import get_queue_client
from tests.app.conftest import JobsEnv, assert_problem

MB = 1024 * 1024


@pytest.mark.parametrize(
    ("body", "expected"),
    [
        # The report: an export with an unbounded free-form options object.
        (
            {"kind": "export", "params": {"format": "cells", "options": {"x": "y" * 1000}}},
            "params.options.x: unknown parameter",
        ),
        (
            {"kind": "export", "params": {"format": "c" * 41}},
            "params.format: String should have at most 40 characters",
        ),
        (
            {"kind": "train_seafeats", "params": {"backbone": "b" * 5000}},
            "params.backbone: String should have at most 40 characters",
        ),
        (
            {"kind": "pretrain_simclr", "params": {"image_ids": [1] * 100_001}},
            "params.image_ids: List should have at most 100000 items",
        ),
        (
            {"kind": "train", "params": {"seaclip": {"epochs": 2, "notes": "n"}}},
            "params.seaclip.notes: unknown parameter",
        ),
        (
            {"kind": "predict", "params": {"source": "batch"}},
            "params.source: unknown parameter",
        ),
    ],
)
def test_oversized_or_unknown_params_answer_422_naming_field_and_bound(
    jobs_env: JobsEnv, body: dict[str, Any], expected: str
) -> None:
    response = jobs_env.api.client.post(f"{jobs_env.base}/jobs", json=body, headers=jobs_env.owner)
    problem = assert_problem(response, 422)
    assert problem["detail"].startswith(expected), problem["detail"]
    assert len(response.content) < 2000  # the refused value is not echoed back
    assert jobs_env.messages() == []


@pytest.fixture
def roomy_app(settings: Settings, tmp_path: Any) -> Iterator[tuple[TestClient, Any]]:
    """The app with the production default for other JSON bodies (16 MB)."""
    app = create_app(settings.model_copy(update={"max_body_bytes": 16 * MB}))
    app.state.queue = get_queue_client(Settings(broker_url="", broker_dir=tmp_path / "broker"))
    with TestClient(app) as client:
        yield client, app
    app.state.engine.dispose()


def test_job_bodies_past_their_route_limit_answer_413(
    roomy_app: tuple[TestClient, Any], jobs_env: JobsEnv
) -> None:
    client, app = roomy_app
    # The same users and project as jobs_env (one database), on the roomier app.
    huge = {"kind": "export", "params": {"format": "cells", "options": {"x": "y" * (15 * MB)}}}
    for path, body in ((f"{jobs_env.base}/jobs", huge), (f"{jobs_env.base}/train", huge["params"])):
        response = client.post(path, json=body, headers=jobs_env.owner)
        problem = assert_problem(response, 413)
        assert "too large" in problem["detail"].lower() or "limit" in problem["detail"].lower()
    with app.state.sessionmaker() as session:
        assert session.query(Job).count() == 0


def test_the_largest_valid_body_fits_the_route_limit(jobs_env: JobsEnv) -> None:
    """The most image ids a job takes, each of ten digits, spaced as json.dumps spaces
    them: refused for what they name (no such images), not for their size."""
    ids = [2**31 - 1 - i for i in range(MAX_IMAGE_IDS)]
    body = json.dumps({"kind": "pretrain_simclr", "params": {"image_ids": ids}}).encode()
    response = jobs_env.api.client.post(
        f"{jobs_env.base}/jobs",
        content=body,
        headers={**jobs_env.owner, "Content-Type": "application/json"},
    )
    problem = assert_problem(response, 404)
    assert problem["detail"].startswith("params.image_ids: 100000 of the ids are not images")


def _other_project(jobs_env: JobsEnv) -> tuple[int, int, int]:
    """Another project's SeaFeats version, pseudo-label job and SeaCLIP version."""
    with jobs_env.api.app.state.sessionmaker() as session:
        other = Project(name="other", classes=list(DEFAULT_CLASSES), prompts={})
        session.add(other)
        session.flush()
        seafeats = ModelVersion(project_id=other.id, kind="seafeats", classes=[])
        seaclip = ModelVersion(project_id=other.id, kind="seaclip", classes=[])
        pseudo = Job(project_id=other.id, kind="pseudo_label", state="succeeded", inputs={})
        session.add_all([seafeats, seaclip, pseudo])
        session.commit()
        return seafeats.id, pseudo.id, seaclip.id


def test_references_to_another_projects_things_answer_404(jobs_env: JobsEnv) -> None:
    client, owner, url = jobs_env.api.client, jobs_env.owner, f"{jobs_env.base}/jobs"
    seafeats, pseudo, seaclip = _other_project(jobs_env)
    cases: list[tuple[dict[str, Any], str]] = [
        ({"kind": "train_seafeats", "params": {"init": f"model:{seafeats}"}}, "params.init"),
        ({"kind": "train_seaclip", "params": {"init": f"model:{seaclip}"}}, "params.init"),
        (
            {"kind": "train_seaclip", "params": {"pseudo_label_job_id": pseudo}},
            "params.pseudo_label_job_id",
        ),
        ({"kind": "evaluate", "params": {"model_version_id": seafeats}}, "params.model_version_id"),
        (
            {"kind": "train", "params": {"seaclip": {"pseudo_label_job_id": pseudo}}},
            "params.seaclip.pseudo_label_job_id",
        ),
        (
            {"kind": "train", "params": {"seafeats": {"init": f"model:{seafeats}"}}},
            "params.seafeats.init",
        ),
    ]
    for body, field in cases:
        problem = assert_problem(client.post(url, json=body, headers=owner), 404)
        assert problem["detail"].startswith(field), problem["detail"]
    # The Train button's own route checks its steps the same way.
    steps: list[dict[str, Any]] = [
        {"seaclip": {"pseudo_label_job_id": pseudo}},
        {"seafeats": {"init": f"model:{seafeats}"}},
    ]
    for body in steps:
        problem = assert_problem(
            client.post(f"{jobs_env.base}/train", json=body, headers=owner), 404
        )
        assert "in this project" in problem["detail"]
    assert jobs_env.messages() == []


def test_job_list_and_stream_echo_a_bounded_summary_of_inputs(jobs_env: JobsEnv) -> None:
    """A job row holding huge inputs (stored before the limits, or by other code) is
    listed and streamed as a summary with the full sizes named."""
    client, owner = jobs_env.api.client, jobs_env.owner
    with jobs_env.api.app.state.sessionmaker() as session:
        for n in range(3):
            session.add(
                Job(
                    project_id=jobs_env.survey.project_id,
                    kind="export",
                    state="failed",
                    inputs={
                        "format": "cells",
                        "options": {f"x{n}": "y" * MB},
                        "image_ids": list(range(100_000)),
                    },
                )
            )
        session.commit()
    listing = client.get(f"{jobs_env.base}/jobs", headers=owner)
    assert listing.status_code == 200 and len(listing.content) < 30_000, len(listing.content)
    job = listing.json()["items"][0]
    assert len(job["inputs"]["image_ids"]) == ECHO_ITEMS
    assert len(job["inputs"]["options"]["x2"]) == ECHO_CHARS + 1
    assert job["input_sizes"] == {"image_ids": 100_000, "options.x2": MB}
    single = client.get(f"{jobs_env.base}/jobs/{job['id']}", headers=owner)
    assert len(single.content) < 10_000
    with client.stream("GET", f"{jobs_env.base}/jobs/events?timeout=1", headers=owner) as stream:
        text = "".join(stream.iter_text())
    events = [block for block in text.split("\n\n") if block.startswith("id:")]
    assert len(events) == 3 and len(text) < 30_000, len(text)
    data = json.loads(dict(line.split(": ", 1) for line in events[0].splitlines())["data"])
    assert data["input_sizes"]["image_ids"] == 100_000
