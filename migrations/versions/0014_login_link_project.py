"""A sign-in link remembers the project its invitation was for, so the person who uses
it lands in that project once their password is set.

Revision ID: 0014_login_link_project
Revises: 0013_ids_never_reused
Create Date: 2026-12-24 08:30:00
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0014_login_link_project"
down_revision: str | None = "0013_ids_never_reused"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    # The foreign key rebuilds the table on SQLite: it keeps AUTOINCREMENT and its
    # high-water mark, so a link id is never handed out twice.
    with (
        _keeping_ids(),
        op.batch_alter_table("login_links", table_kwargs={"sqlite_autoincrement": True}) as batch,
    ):
        batch.add_column(sa.Column("project_id", sa.Integer(), nullable=True))
        batch.create_foreign_key(
            op.f("fk_login_links_project_id_projects"),
            "projects",
            ["project_id"],
            ["id"],
            ondelete="SET NULL",
        )


def downgrade() -> None:
    with (
        _keeping_ids(),
        op.batch_alter_table("login_links", table_kwargs={"sqlite_autoincrement": True}) as batch,
    ):
        batch.drop_constraint(op.f("fk_login_links_project_id_projects"), type_="foreignkey")
        batch.drop_column("project_id")


@contextlib.contextmanager
def _keeping_ids() -> Iterator[None]:
    """Restore SQLite's high-water mark of link ids after a rebuild (PostgreSQL's
    sequence survives a table change)."""
    connection = op.get_bind()
    if connection.dialect.name != "sqlite":
        yield
        return
    mark = connection.execute(
        sa.text("SELECT seq FROM sqlite_sequence WHERE name = 'login_links'")
    ).scalar()
    largest = connection.execute(sa.text("SELECT MAX(id) FROM login_links")).scalar()
    yield
    keep = max(int(mark or 0), int(largest or 0))
    if keep:
        connection.execute(sa.text("DELETE FROM sqlite_sequence WHERE name = 'login_links'"))
        connection.execute(
            sa.text("INSERT INTO sqlite_sequence (name, seq) VALUES ('login_links', :mark)"),
            {"mark": keep},
        )
