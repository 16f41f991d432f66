"""A SQLite database the service creates is readable by its owner only, as the secret
key is: it holds password hashes and session tokens (finding: created 0644)."""

from __future__ import annotations

import stat
from pathlib import Path

from sqlalchemy import text

from app.db import create_db_engine


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_a_new_sqlite_database_and_its_wal_files_are_private(tmp_path: Path) -> None:
    path = tmp_path / "data" / "seagrass.db"
    engine = create_db_engine(f"sqlite:///{path}")
    try:
        with engine.begin() as connection:
            connection.execute(text("CREATE TABLE t (x INTEGER)"))
            connection.execute(text("INSERT INTO t VALUES (1)"))
        with engine.connect() as connection:
            # While a connection is open the WAL and shared-memory files exist.
            assert connection.execute(text("SELECT x FROM t")).scalar() == 1
            files = [path, path.with_name(path.name + "-wal"), path.with_name(path.name + "-shm")]
            assert [p.exists() for p in files] == [True, True, True]
            assert [oct(_mode(p) & 0o077) for p in files] == ["0o0"] * 3
    finally:
        engine.dispose()


def test_an_existing_database_keeps_the_mode_its_owner_gave_it(tmp_path: Path) -> None:
    path = tmp_path / "shared.db"
    path.touch()
    path.chmod(0o640)
    engine = create_db_engine(f"sqlite:///{path}")
    try:
        with engine.begin() as connection:
            connection.execute(text("CREATE TABLE t (x INTEGER)"))
    finally:
        engine.dispose()
    assert _mode(path) == 0o640
