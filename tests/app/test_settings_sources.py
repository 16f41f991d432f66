"""One settings object per process: ``get_settings()`` (the environment) is read only
where a process starts; everything else is handed the settings of the process it runs
in, so an API made with ``create_app(settings)`` answers by those settings alone."""

from __future__ import annotations

import ast
import datetime as dt
import json
from collections.abc import Iterator
from pathlib import Path

import pytest
from sqlalchemy import select

from app.config import Settings, get_settings
from app.installation import service as installation
from app.installation.models import WorkerHeartbeat
from app.webhooks.models import WebhookDelivery
from tests.app.conftest import JobsEnv

ROOT = Path(__file__).resolve().parents[2]

# The modules that may read the environment, each because a process starts there.
ENTRY_POINTS = {
    "app/config.py": "defines get_settings",
    "app/main.py": "create_app's default, when the API process is started without settings",
    "app/cli.py": "the seagrass command's subcommands",
    "app/installation/cli.py": "seagrass weights",
    "app/imports/cli.py": "seagrass import",
    "app/backup/cli.py": "seagrass backup and restore",
    "app/worker_cli.py": "seagrass worker, which starts worker processes",
    "worker/celery_app.py": "the worker process's one settings object",
}

APP_VALUES = {
    "worker_heartbeat_s": 600.0,
    "public_url": "https://app-settings.example.org",
}
ENV_VALUES = {
    "SEAGRASS_WORKER_HEARTBEAT_S": "1",
    "SEAGRASS_PUBLIC_URL": "https://environment.example.org",
    "SEAGRASS_CLIP_PRETRAINED": "",
}


def _uses_of_get_settings(path: Path) -> list[int]:
    """Line numbers where ``path`` refers to ``get_settings`` other than importing it."""
    tree = ast.parse(path.read_text(), filename=str(path))
    return [
        node.lineno
        for node in ast.walk(tree)
        if (isinstance(node, ast.Name) and node.id == "get_settings")
        or (isinstance(node, ast.Attribute) and node.attr == "get_settings")
    ]


def test_only_process_entry_points_read_the_environment() -> None:
    found = {}
    for top in ("app", "worker"):
        for path in sorted((ROOT / top).rglob("*.py")):
            name = path.relative_to(ROOT).as_posix()
            lines = _uses_of_get_settings(path)
            if lines and name not in ENTRY_POINTS:
                found[name] = lines
    assert found == {}, (
        "these modules read get_settings(); take a `settings: Settings` parameter instead "
        f"(the API's views: SettingsDep; a job: handle.settings): {found}"
    )
    missing = [name for name in ENTRY_POINTS if not (ROOT / name).is_file()]
    assert missing == [], f"entry points listed here that no longer exist: {missing}"


@pytest.fixture
def settings(settings: Settings, tmp_path: Path) -> Settings:
    """The app's settings differ from the environment's in every value looked at here."""
    clip_checkpoint = tmp_path / "clip-checkpoint.pt"
    clip_checkpoint.write_bytes(b"weights")
    return settings.model_copy(update={**APP_VALUES, "clip_pretrained": str(clip_checkpoint)})


@pytest.fixture
def other_environment(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    for name, value in ENV_VALUES.items():
        monkeypatch.setenv(name, value)
    get_settings.cache_clear()
    yield
    get_settings.cache_clear()


def test_the_environment_really_differs(other_environment: None, settings: Settings) -> None:
    from_env = get_settings()
    assert from_env.worker_heartbeat_s != settings.worker_heartbeat_s
    assert from_env.base_url() != settings.base_url()
    assert not installation.clip_weights(from_env).available
    assert installation.clip_weights(settings).available


def test_capabilities_count_workers_live_by_the_apps_heartbeat(
    other_environment: None, jobs_env: JobsEnv
) -> None:
    api = jobs_env.api
    with api.app.state.sessionmaker() as session:
        installation.record_heartbeat(session, "gpu@lab", 7, ["train"], "cpu")
        row = session.get(WorkerHeartbeat, "gpu@lab#7")
        assert row is not None
        # Stale by the environment's three-second window, live by the app's half hour.
        row.seen_at = row.seen_at - dt.timedelta(minutes=1)
        session.commit()
    body = api.client.get("/api/v1/capabilities", headers=jobs_env.owner).json()
    assert body["queues"]["train"]["live"] is True, body["queues"]


def test_the_train_plan_sees_the_apps_clip_weights(
    other_environment: None, jobs_env: JobsEnv
) -> None:
    response = jobs_env.api.client.get(f"{jobs_env.base}/train", headers=jobs_env.owner)
    assert response.status_code == 200, response.text
    steps = {step["step"]: step for step in response.json()["plan"]["steps"]}
    assert steps["seaclip"]["run"] is True, steps["seaclip"]


def test_a_test_delivery_links_to_the_apps_public_url(
    other_environment: None, jobs_env: JobsEnv
) -> None:
    client, pid = jobs_env.api.client, jobs_env.survey.project_id
    created = client.post(
        f"/api/v1/projects/{pid}/webhooks",
        json={"url": "https://example.org/hooks", "events": ["training.finished"]},
        headers=jobs_env.owner,
    )
    assert created.status_code == 201, created.text
    sent = client.post(
        f"/api/v1/projects/{pid}/webhooks/{created.json()['id']}/test", headers=jobs_env.owner
    )
    assert sent.status_code == 202, sent.text
    with jobs_env.api.app.state.sessionmaker() as session:
        [delivery] = session.scalars(select(WebhookDelivery))
        links = json.loads(delivery.body)["links"]
    assert links["project"].startswith(APP_VALUES["public_url"] + "/"), links


def test_the_job_reaper_runs_on_the_apps_settings(jobs_env: JobsEnv) -> None:
    app = jobs_env.api.app
    assert app.state.job_reaper.settings is app.state.settings
