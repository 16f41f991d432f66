"""Jobs that were queued or running when the backup was taken, after ``seagrass
restore``: running ones fail with the reason, queued ones go to the new installation's
queue (or fail with the reason when it cannot be reached); none waits forever."""

from __future__ import annotations

import io
import json
from pathlib import Path

import pytest
from sqlalchemy import select

from app import cli
from app.config import Settings, get_settings
from app.db import create_db_engine, make_sessionmaker
from app.flows.after_restore import INTERRUPTED
from app.jobs import service as jobs
from app.jobs.models import Job
from app.models import load_all_models
from app.projects.models import DEFAULT_CLASSES, Project
from app.queue import embedded_folders


def _use_data_dir(monkeypatch: pytest.MonkeyPatch, data_dir: Path, **env: str) -> Settings:
    monkeypatch.setenv("SEAGRASS_DATA_DIR", str(data_dir))
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    get_settings.cache_clear()
    return get_settings()


def _jobs(settings: Settings) -> dict[str, Job]:
    load_all_models()
    engine = create_db_engine(settings.database_url)
    try:
        with make_sessionmaker(engine)() as session:
            return {str(j.inputs.get("name")): j for j in session.scalars(select(Job))}
    finally:
        engine.dispose()


def _backup_with_jobs(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> str:
    """A source installation holding a running, a queued and a cancel-asked queued job,
    backed up; returns the backup folder."""
    monkeypatch.chdir(tmp_path)
    source = _use_data_dir(monkeypatch, tmp_path / "lab")
    monkeypatch.setattr("sys.stdin", io.StringIO("long enough password\n"))
    assert cli.main(["create-user", "--email", "ann@example.org", "--password-stdin"]) == 0
    load_all_models()
    engine = create_db_engine(source.database_url)
    with make_sessionmaker(engine)() as session:
        project = Project(name="Bay", classes=list(DEFAULT_CLASSES), prompts={})
        session.add(project)
        session.flush()
        for name, kind, state, cancel in (
            ("training", "train_seafeats", "running", False),
            ("export", "export", "queued", False),
            ("unwanted", "predict", "queued", True),
        ):
            session.add(
                Job(
                    project_id=project.id,
                    celery_task_id=f"old-{name}",
                    kind=kind,
                    state=state,
                    inputs={"name": name},
                    cancel_requested=cancel,
                    exclusive_key=jobs.exclusive_key(project.id, kind),
                    attempts=1 if state == "running" else 0,
                    worker="old-host:42" if state == "running" else None,
                )
            )
        session.commit()
    engine.dispose()
    backups = str(tmp_path / "backups")
    assert cli.main(["backup", "--to", backups]) == 0
    capsys.readouterr()
    return backups


def test_restore_fails_running_jobs_and_queues_queued_ones_again(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    backups = _backup_with_jobs(tmp_path, monkeypatch, capsys)
    restored = _use_data_dir(monkeypatch, tmp_path / "new-laptop")
    assert cli.main(["restore", "--from", backups]) == 0
    out = capsys.readouterr().out
    assert "1 queued jobs sent to the queue again" in out and "1 jobs failed" in out
    found = _jobs(restored)
    training = found["training"]
    assert training.state == "failed" and training.error == INTERRUPTED
    assert training.exclusive_key is None and training.finished_at is not None
    export = found["export"]
    assert export.state == "queued" and "queued again after the restore" in export.message
    assert found["unwanted"].state == "cancelled"
    # The export's task waits in this installation's (embedded) queue for a worker.
    messages = list(embedded_folders(restored)["messages"].glob("*.msg"))
    assert len(messages) == 1
    body = json.loads(messages[0].read_text())
    assert body["headers"]["task"] == "seagrass.export"
    # Under a new task id, so a message the old broker may still hold is dropped.
    assert body["headers"]["id"] == export.celery_task_id != "old-export"
    get_settings.cache_clear()


def test_restore_fails_queued_jobs_when_the_queue_is_unreachable(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    backups = _backup_with_jobs(tmp_path, monkeypatch, capsys)
    restored = _use_data_dir(
        monkeypatch,
        tmp_path / "new-server",
        SEAGRASS_BROKER_URL="redis://127.0.0.1:1/0",
        SEAGRASS_BROKER_CONNECT_TIMEOUT_S="0.5",
    )
    assert cli.main(["restore", "--from", backups]) == 0
    assert "2 jobs failed" in capsys.readouterr().out
    export = _jobs(restored)["export"]
    assert export.state == "failed" and export.exclusive_key is None
    assert "could not be reached during the restore" in (export.error or "")
    assert "start it again" in (export.error or "")
    get_settings.cache_clear()
