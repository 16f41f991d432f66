"""Fixtures of the job tests: a session factory on the database under test."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from sqlalchemy.orm import Session, sessionmaker

from app.db import create_db_engine, make_sessionmaker
from app.models import load_all_models


@pytest.fixture
def factory(database_url: str) -> Iterator[sessionmaker[Session]]:
    load_all_models()
    engine = create_db_engine(database_url)
    yield make_sessionmaker(engine)
    engine.dispose()
