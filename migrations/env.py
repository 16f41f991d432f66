"""Alembic environment: the models' metadata and the service settings' database URL."""

from __future__ import annotations

from alembic import context
from sqlalchemy.engine import Connection
from sqlalchemy.exc import IntegrityError

from app.config import get_settings
from app.db import UTCDateTime, create_db_engine, normalise_url
from app.models import load_all_models

config = context.config
target_metadata = load_all_models()


def _url() -> str:
    url = config.get_main_option("sqlalchemy.url")
    return normalise_url(url) if url else get_settings().database_url


def _render_item(type_: str, obj: object, autogen_context: object) -> str | bool:
    # Revisions use plain SQLAlchemy types, so they never depend on app code.
    if type_ == "type" and isinstance(obj, UTCDateTime):
        return "sa.DateTime(timezone=True)"
    return False


def _without_sqlite_foreign_keys(connection: Connection) -> bool:
    """Turn SQLite's foreign keys off for the migrations; True when they were on.

    Batch mode recreates a table (new table, copy, drop the old, rename): with foreign
    keys on, dropping the old ``projects`` would cascade-delete every image, label and
    membership. The pragma only works outside a transaction, hence the commit."""
    if connection.dialect.name != "sqlite":
        return False
    was_on = bool(connection.exec_driver_sql("PRAGMA foreign_keys").scalar())
    connection.exec_driver_sql("PRAGMA foreign_keys=OFF")
    connection.commit()
    return was_on


def _restore_sqlite_foreign_keys(connection: Connection) -> None:
    """Check that the migrated rows still satisfy every foreign key; turn them back on."""
    broken = connection.exec_driver_sql("PRAGMA foreign_key_check").fetchall()
    connection.commit()
    if broken:
        raise IntegrityError("PRAGMA foreign_key_check", None, Exception(f"broken: {broken[:5]}"))
    connection.exec_driver_sql("PRAGMA foreign_keys=ON")
    connection.commit()


def _migrate(connection: Connection) -> None:
    foreign_keys = _without_sqlite_foreign_keys(connection)
    _configure(connection)
    with context.begin_transaction():
        context.run_migrations()
    if foreign_keys:
        _restore_sqlite_foreign_keys(connection)


def _configure(connection: Connection) -> None:
    context.configure(
        connection=connection,
        target_metadata=target_metadata,
        # SQLite cannot ALTER most things; batch mode recreates the table instead.
        render_as_batch=connection.dialect.name == "sqlite",
        compare_type=True,
        render_item=_render_item,
    )


def run_offline() -> None:
    url = _url()
    context.configure(
        url=url,
        target_metadata=target_metadata,
        literal_binds=True,
        render_as_batch=url.startswith("sqlite"),
    )
    with context.begin_transaction():
        context.run_migrations()


def run_online() -> None:
    connection = config.attributes.get("connection")
    if connection is not None:
        _migrate(connection)
        return
    engine = create_db_engine(_url())
    try:
        with engine.connect() as connection:
            _migrate(connection)
    finally:
        engine.dispose()


if context.is_offline_mode():
    run_offline()
else:
    run_online()
