"""Fresh, empty databases for tests that build a schema themselves (migrations,
restores): a new SQLite path, or a new PostgreSQL database dropped afterwards."""

from __future__ import annotations

import contextlib
import secrets
from collections.abc import Iterator

import psycopg
from sqlalchemy.engine import make_url


@contextlib.contextmanager
def fresh_postgres_database(server_url: str, prefix: str = "seagrass_fresh") -> Iterator[str]:
    """The URL of a new empty database on the server ``server_url`` names."""
    name = f"{prefix}_{secrets.token_hex(4)}"
    dsn = make_url(server_url).set(drivername="postgresql").render_as_string(hide_password=False)
    with psycopg.connect(dsn, autocommit=True) as connection:
        connection.execute(f'CREATE DATABASE "{name}"')
    try:
        yield make_url(server_url).set(database=name).render_as_string(hide_password=False)
    finally:
        with psycopg.connect(dsn, autocommit=True) as connection:
            connection.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
