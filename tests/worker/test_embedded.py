"""The embedded broker used by ``seagrass serve``: no server, message files under the
data folder, a real worker subprocess started the way ``serve`` starts it, and a job
submitted through the HTTP API that reaches succeeded."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from app.auth import service as auth_service
from app.auth.models import Membership
from app.config import Settings
from app.main import create_app
from app.modelversions import service as registry
from app.worker_cli import start_embedded_worker, stop_embedded_worker
from tests.support.factories import add_model_version, make_project
from tests.support.worker import worker_env
from tests.worker.conftest import make_stack

pytestmark = [pytest.mark.slow, pytest.mark.timeout(120)]


@pytest.fixture
def embedded(
    tmp_path: Path, tiny_clip: tuple[Path, Path], monkeypatch: pytest.MonkeyPatch
) -> Iterator[Settings]:
    stack = make_stack(tmp_path / "embedded", "", tiny_clip)
    for key, value in worker_env(
        stack.database_url, stack.storage_dir, "", stack.broker_dir
    ).items():
        monkeypatch.setenv(key, value)
    settings = Settings(broker_url="", broker_dir=stack.broker_dir, worker_torch_threads=1)
    yield settings


def test_serve_path_runs_a_job_on_the_embedded_broker(embedded: Settings, tmp_path: Path) -> None:
    import os

    database_url = os.environ["SEAGRASS_DATABASE_URL"]
    storage_dir = Path(os.environ["SEAGRASS_STORAGE_DIR"])
    app = create_app(Settings(database_url=database_url, storage_dir=storage_dir, secret_key="k"))
    from app.queue import get_queue_client

    app.state.queue = get_queue_client(embedded)
    with app.state.sessionmaker() as session:
        survey = make_project(session, app.state.storage, tmp_path, images=2)
        version = add_model_version(session, app.state.storage, tmp_path, survey.project_id)
        registry.promote(session, version, None)
        user = auth_service.create_user(session, "solo@example.org", "pw-pw-pw-pw")
        _, token = auth_service.create_api_token(session, user, "t")
        session.add(Membership(project_id=survey.project_id, user_id=user.id, role="annotator"))
        session.commit()
    headers = {"Authorization": f"Bearer {token}"}
    process = start_embedded_worker(embedded, limit_api_threads=False)
    assert process is not None
    # Its jobs yield the CPU to the API's requests.
    expected = min(19, os.getpriority(os.PRIO_PROCESS, 0) + embedded.embedded_worker_niceness)
    assert os.getpriority(os.PRIO_PROCESS, process.pid) == expected
    try:
        with TestClient(app) as client:
            base = f"/api/v1/projects/{survey.project_id}/jobs"
            response = client.post(base, json={"kind": "predict"}, headers=headers)
            assert response.status_code == 202, response.text
            job_id = response.json()["id"]
            # The message is a file on disk until the worker takes it.
            deadline = time.monotonic() + 90
            while True:
                job = client.get(f"{base}/{job_id}", headers=headers).json()
                if job["state"] in ("succeeded", "failed", "cancelled"):
                    break
                assert time.monotonic() < deadline, job
                time.sleep(0.1)
            assert job["state"] == "succeeded", job["error"]
            assert job["result"]["predicted"] == 2
            preds = client.get(
                f"/api/v1/projects/{survey.project_id}/images/{survey.image_ids[0]}/predictions",
                headers=headers,
            )
            assert preds.status_code == 200 and preds.json()[0]["model_version_id"] == version.id
    finally:
        stop_embedded_worker(process, timeout_s=5)
    assert process.poll() is not None
    assert not list((embedded.broker_dir / "messages").glob("*.msg"))


def test_embedded_worker_is_not_started_with_redis_unless_asked() -> None:
    redis = Settings(broker_url="redis://127.0.0.1:6379/11")
    assert start_embedded_worker(redis, limit_api_threads=False) is None
    never = Settings(broker_url="", embedded_worker="never")
    assert start_embedded_worker(never, limit_api_threads=False) is None
