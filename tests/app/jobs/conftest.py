"""Jobs API fixtures: the service app (SQLite and PostgreSQL, from tests/app/conftest.py)
with a real embedded-broker queue client writing message files to a temp folder."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from app.config import Settings
from app.queue import get_queue_client
from tests.app.conftest import Api
from tests.worker.helpers import SurveyProject, make_project


@dataclass
class JobsEnv:
    api: Api
    owner: dict[str, str]
    survey: SurveyProject
    broker_dir: Path

    @property
    def base(self) -> str:
        return f"/api/v1/projects/{self.survey.project_id}"

    def messages(self) -> list[Path]:
        return sorted((self.broker_dir / "messages").glob("*.msg"))


@pytest.fixture
def jobs_env(api: Api, tmp_path: Path) -> Iterator[JobsEnv]:
    broker_dir = tmp_path / "broker"
    api.app.state.queue = get_queue_client(Settings(broker_url="", broker_dir=broker_dir))
    owner = api.user("owner@example.org")
    project = api.project(owner)
    with api.app.state.sessionmaker() as session:
        survey = make_project(session, api.app.state.storage, tmp_path, images=4)
        # Hand the synthetic project to the API user: same rows, owner's membership.
        from app.auth.models import Membership

        session.add(
            Membership(
                project_id=survey.project_id, user_id=api.users["owner@example.org"], role="admin"
            )
        )
        session.commit()
    del project
    yield JobsEnv(api=api, owner=owner, survey=survey, broker_dir=broker_dir)
