"""Flows run as the worker runs them: its settings come from the environment."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from app.config import Settings, get_settings
from tests.app.conftest import JobsEnv

PUBLIC = "https://seagrass.example.org"


@pytest.fixture
def env(
    jobs_env: JobsEnv, settings: Settings, monkeypatch: pytest.MonkeyPatch
) -> Iterator[JobsEnv]:
    """A worker's settings (its environment): this test's files and broker, a public URL."""
    for key, value in {
        "SEAGRASS_DATA_DIR": str(settings.data_dir),
        "SEAGRASS_DATABASE_URL": settings.database_url,
        "SEAGRASS_STORAGE_DIR": str(settings.storage_dir),
        "SEAGRASS_BROKER_URL": "",
        "SEAGRASS_BROKER_DIR": str(jobs_env.broker_dir),
        "SEAGRASS_PUBLIC_URL": PUBLIC + "/",
    }.items():
        monkeypatch.setenv(key, value)
    get_settings.cache_clear()
    yield jobs_env
    get_settings.cache_clear()
