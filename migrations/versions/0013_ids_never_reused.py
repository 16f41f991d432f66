"""Ids are never reused on SQLite: every table with an integer id becomes AUTOINCREMENT.

Without it SQLite hands the id of the newest row to the next insert once that row is
deleted, so a deleted model version, image or job would come back as a different one
under the same id (to caches, to browsers, to API clients holding the old id). Each
table is rebuilt (batch mode, every row copied) and its ``sqlite_sequence`` high-water
mark set to the largest id it has held that SQLite still knows of: the existing mark
when the table already had one, else its largest id. An id freed before this revision
by deleting the newest row left no trace, so it is not known here.

PostgreSQL sequences never hand an id out twice: nothing changes there.

Revision ID: 0013_ids_never_reused
Revises: 0012_point_imports
Create Date: 2026-12-24 05:20:00
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0013_ids_never_reused"
down_revision: str | None = "0012_point_imports"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

# Every table with an integer ``id`` at this revision (migrations do not import the
# app's models, whose tables move on).
TABLES = (
    "users",
    "projects",
    "memberships",
    "api_tokens",
    "browser_sessions",
    "login_links",
    "images",
    "image_labels",
    "patch_labels",
    "label_events",
    "jobs",
    "model_versions",
    "predictions",
    "pseudo_label_cache",
)


def _high_water(connection: sa.Connection, table: str) -> int:
    """The largest id ``table`` has held that SQLite knows of."""
    largest = connection.execute(sa.text(f'SELECT MAX(id) FROM "{table}"')).scalar() or 0
    has_sequence = connection.execute(
        sa.text("SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = 'sqlite_sequence'")
    ).scalar()
    if not has_sequence:
        return int(largest)
    mark = connection.execute(
        sa.text("SELECT seq FROM sqlite_sequence WHERE name = :table"), {"table": table}
    ).scalar()
    return max(int(largest), int(mark or 0))


def _set_high_water(connection: sa.Connection, table: str, mark: int) -> None:
    if mark <= 0:
        return
    updated = connection.execute(
        sa.text("UPDATE sqlite_sequence SET seq = :mark WHERE name = :table"),
        {"mark": mark, "table": table},
    ).rowcount
    if not updated:
        connection.execute(
            sa.text("INSERT INTO sqlite_sequence (name, seq) VALUES (:table, :mark)"),
            {"mark": mark, "table": table},
        )


def _check_foreign_keys_off(connection: sa.Connection) -> None:
    # Rebuilding a parent table drops it; with foreign keys on, that drop deletes every
    # child row through ON DELETE CASCADE. migrations/env.py turns them off on SQLite
    # (and checks every foreign key before it turns them on again).
    if connection.execute(sa.text("PRAGMA foreign_keys")).scalar():
        raise RuntimeError(
            "SQLite foreign keys are on while tables are rebuilt; run this migration "
            "through `seagrass db upgrade` (Alembic's env.py turns them off first)"
        )


def _rebuild(autoincrement: bool) -> None:
    connection = op.get_bind()
    if connection.dialect.name != "sqlite":
        return
    _check_foreign_keys_off(connection)
    for table in TABLES:
        mark = _high_water(connection, table)
        with op.batch_alter_table(
            table, recreate="always", table_kwargs={"sqlite_autoincrement": autoincrement}
        ):
            pass
        # Kept on the way down too (SQLite ignores it there), so a downgrade and a new
        # upgrade still never reuse an id.
        _set_high_water(connection, table, mark)


def upgrade() -> None:
    _rebuild(autoincrement=True)


def downgrade() -> None:
    _rebuild(autoincrement=False)
