"""Consistent database snapshots, and loading them back.

SQLite: sqlite3's online backup API copies the live database into a file in one step
(one read transaction, so writers go on and the copy is one instant of the database).

PostgreSQL: every table's rows in one ``SERIALIZABLE READ ONLY DEFERRABLE`` transaction
(one instant, and it never makes a writer fail), as gzipped JSON lines. Not pg_dump: a
pg_dump must be at least the server's version, and is often missing where the service
runs (slim containers, a laptop restoring a lab's backup); this needs nothing but the
service's own driver, and restores into any server version the migrations support.

The same snapshot names the stored files the database refers to, so a backup copies
exactly those: a file uploaded after the snapshot is not needed, and none it needs is
left out.
"""

from __future__ import annotations

import datetime as dt
import gzip
import json
import re
import sqlite3
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sqlalchemy import DateTime, create_engine, inspect, text
from sqlalchemy.engine import Connection, Engine, make_url

from app.backup.rows import ALEMBIC_TABLE, count_rows, is_json, iter_rows, reflect
from app.backup.schemas import Dialect, DumpMethod, FileRole
from app.backup.target import BackupError
from app.db import create_db_engine

_HEX_KEY = re.compile(r"[0-9a-f]{64}")
FORMAT_HEADER = "seagrass-rows"
INSERT_BATCH = 1000


@dataclass
class DatabaseSnapshot:
    """What one snapshot of the database produced, in files under a scratch folder."""

    dialect: Dialect
    method: DumpMethod
    revision: str
    files: list[tuple[str, Path, int | None]]  # (name, file, rows)
    counts: dict[str, int]
    references: dict[str, FileRole]
    sequences: dict[str, tuple[int, bool]] = field(default_factory=dict)


def dialect_of(url: str) -> Dialect:
    name = make_url(url).get_backend_name()
    if name == "sqlite":
        return "sqlite"
    if name == "postgresql":
        return "postgresql"
    raise BackupError(f"backups support SQLite and PostgreSQL databases, not {name}")


def sqlite_path(url: str) -> Path:
    database = make_url(url).database
    if not database or database == ":memory:" or database.startswith("file:"):
        raise BackupError("back up and restore a SQLite database in a file (not in memory)")
    return Path(database).expanduser()


def _artefact_keys(value: Any) -> Iterator[str]:
    """Storage keys inside job results and hyperparameters: values of ``*_key`` entries
    that are 64 hex digits (``cells_key``, ``encoder_key``, ``file_key``)."""
    if isinstance(value, dict):
        for name, item in value.items():
            if str(name).endswith("_key") and isinstance(item, str) and _HEX_KEY.fullmatch(item):
                yield item
            else:
                yield from _artefact_keys(item)
    elif isinstance(value, list):
        for item in value:
            yield from _artefact_keys(item)


def referenced_files(connection: Connection) -> dict[str, FileRole]:
    """Every stored object the database refers to, with why. A new column that holds a
    storage key belongs here (keys inside job results are found by their ``_key`` name)."""
    found: dict[str, FileRole] = {}
    documents = connection.execute(
        text(
            "SELECT CAST(result AS TEXT) FROM jobs WHERE result IS NOT NULL"
            " UNION ALL SELECT CAST(hyperparameters AS TEXT) FROM model_versions"
        )
    ).scalars()
    for document in documents:
        for key in _artefact_keys(json.loads(document) if document else None):
            found[key] = "artefact"
    bundles = "SELECT file_key FROM model_versions WHERE file_key IS NOT NULL"
    for key in connection.execute(text(bundles)).scalars():
        found[str(key)] = "bundle"
    for key in connection.execute(text("SELECT DISTINCT sha256 FROM images")).scalars():
        found[str(key)] = "image"
    return found


def _revision(connection: Connection) -> str:
    try:
        revision = connection.execute(text(f"SELECT version_num FROM {ALEMBIC_TABLE}")).scalar()
    except Exception:
        revision = None
    if not revision:
        raise BackupError("the database has no schema yet (run `seagrass db upgrade`)")
    return str(revision)


def snapshot_database(url: str, scratch: Path) -> DatabaseSnapshot:
    """A consistent snapshot of the database at ``url``, written under ``scratch``."""
    if dialect_of(url) == "sqlite":
        return _snapshot_sqlite(sqlite_path(url), scratch)
    engine = create_db_engine(url)
    try:
        return _snapshot_postgres(engine, scratch)
    finally:
        engine.dispose()


def _snapshot_sqlite(source: Path, scratch: Path) -> DatabaseSnapshot:
    if not source.is_file():
        raise BackupError("the SQLite database file does not exist; nothing to back up")
    copy = scratch / "seagrass.db"
    live = sqlite3.connect(source, timeout=30)
    try:
        target = sqlite3.connect(copy)
        try:
            live.backup(target)  # all pages in one step: one read transaction
            # A self-contained file (no -wal beside it): the header says rollback journal.
            target.execute("PRAGMA journal_mode=DELETE")
        finally:
            target.close()
    finally:
        live.close()
    engine = create_engine(f"sqlite:///{copy}")
    try:
        with engine.connect() as connection:
            counts = {t.name: count_rows(connection, t) for t in reflect(connection)}
            return DatabaseSnapshot(
                dialect="sqlite",
                method="sqlite-file",
                revision=_revision(connection),
                files=[("sqlite", copy, None)],
                counts=counts,
                references=referenced_files(connection),
            )
    finally:
        engine.dispose()


def _encode(value: Any) -> Any:
    if isinstance(value, dt.datetime):
        return value.isoformat()
    if value is None or isinstance(value, int | float | str):
        return value
    raise BackupError(f"cannot back up a database value of type {type(value).__name__}")


def _snapshot_postgres(engine: Engine, scratch: Path) -> DatabaseSnapshot:
    with (
        engine.connect().execution_options(
            isolation_level="SERIALIZABLE", postgresql_readonly=True, postgresql_deferrable=True
        ) as connection,
        connection.begin(),
    ):
        revision = _revision(connection)
        files: list[tuple[str, Path, int | None]] = []
        counts: dict[str, int] = {}
        for table in reflect(connection):
            path = scratch / f"{table.name}.jsonl.gz"
            rows = 0
            # mtime=0: the same rows give the same bytes, so an unchanged table is
            # stored once across backups.
            with path.open("wb") as raw, gzip.GzipFile(fileobj=raw, mode="wb", mtime=0) as out:
                header = {"format": FORMAT_HEADER, "table": table.name, "columns": table.c.keys()}
                out.write(json.dumps(header).encode() + b"\n")
                for row in iter_rows(connection, table):
                    out.write(json.dumps([_encode(v) for v in row]).encode() + b"\n")
                    rows += 1
            files.append((table.name, path, rows))
            counts[table.name] = rows
        sequences = {
            str(name): (int(last), bool(called))
            for name, last, called in connection.execute(
                text(
                    "SELECT schemaname || '.' || sequencename, COALESCE(last_value, 1),"
                    " last_value IS NOT NULL FROM pg_sequences"
                    " WHERE schemaname = current_schema()"
                )
            )
        }
        return DatabaseSnapshot(
            dialect="postgresql",
            method="rows-jsonl",
            revision=revision,
            files=files,
            counts=counts,
            references=referenced_files(connection),
            sequences=sequences,
        )


def database_is_empty(url: str) -> bool:
    """True when the database has no tables at all (a SQLite file may not exist yet)."""
    if dialect_of(url) == "sqlite":
        path = sqlite_path(url)
        if not path.exists() or path.stat().st_size == 0:
            return True
    engine = create_db_engine(url)
    try:
        with engine.connect() as connection:
            return not inspect(connection).get_table_names()
    finally:
        engine.dispose()


def _read_table_file(path: Path, table_name: str) -> tuple[list[str], Iterator[list[Any]]]:
    handle = gzip.open(path, "rb")  # noqa: SIM115 - closed by the row iterator
    header = json.loads(handle.readline() or b"{}")
    if header.get("format") != FORMAT_HEADER or header.get("table") != table_name:
        handle.close()
        raise BackupError(f"the dump of table {table_name} is not a seagrass table dump")

    def rows() -> Iterator[list[Any]]:
        with handle:
            for line in handle:
                yield json.loads(line)

    return [str(c) for c in header["columns"]], rows()


def load_postgres(
    url: str, table_files: dict[str, Path], sequences: dict[str, tuple[int, bool]]
) -> None:
    """Load dumped rows into a database migrated to the dump's revision, in one
    transaction, and set every sequence where the source's stood."""
    engine = create_db_engine(url)
    try:
        with engine.begin() as connection:
            quote = connection.dialect.identifier_preparer.quote
            for table in reflect(connection):
                if table.name not in table_files:
                    raise BackupError(f"the backup has no rows for table {table.name}")
                columns, rows = _read_table_file(table_files[table.name], table.name)
                if set(columns) != set(table.c.keys()):
                    raise BackupError(
                        f"table {table.name}: the backup's columns {sorted(columns)} differ "
                        f"from the migrated schema's {sorted(table.c.keys())}"
                    )
                dates = [isinstance(table.c[c].type, DateTime) for c in columns]
                places = ", ".join(
                    "CAST(%s AS json)" if is_json(table, c) else "%s" for c in columns
                )
                sql = (
                    f"INSERT INTO {quote(table.name)} ({', '.join(quote(c) for c in columns)})"
                    f" VALUES ({places})"
                )
                batch: list[tuple[Any, ...]] = []
                for row in rows:
                    batch.append(
                        tuple(
                            dt.datetime.fromisoformat(v) if date and v is not None else v
                            for v, date in zip(row, dates, strict=True)
                        )
                    )
                    if len(batch) >= INSERT_BATCH:
                        connection.exec_driver_sql(sql, batch)
                        batch = []
                if batch:
                    connection.exec_driver_sql(sql, batch)
            for name, (last, called) in sequences.items():
                connection.execute(
                    text("SELECT setval(CAST(:name AS regclass), :last, :called)"),
                    {"name": name, "last": last, "called": called},
                )
    finally:
        engine.dispose()
