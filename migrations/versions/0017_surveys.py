"""Survey structure: surveys (visits, named and optionally dated), each image's survey
and transect, and a project's cover settings (cover classes, groups of classes).

SQLite cannot add a foreign key to a table in place, so ``images`` (and ``projects``,
where Alembic chooses to) is rebuilt there, keeping AUTOINCREMENT and carrying its
high-water mark over so no id is ever handed out twice.

Revision ID: 0017_surveys
Revises: 0016_unmappable_images
Create Date: 2026-12-24 08:30:00
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence

import sqlalchemy as sa
from alembic import op
from alembic.operations import BatchOperations

revision: str = "0017_surveys"
down_revision: str | None = "0016_unmappable_images"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def _high_water(connection: sa.Connection, table: str) -> int:
    largest = connection.execute(sa.text(f'SELECT MAX(id) FROM "{table}"')).scalar() or 0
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


@contextlib.contextmanager
def _altered(table: str) -> Iterator[BatchOperations]:
    """``batch_alter_table`` that keeps the table's AUTOINCREMENT and id mark on SQLite."""
    connection = op.get_bind()
    sqlite = connection.dialect.name == "sqlite"
    mark = _high_water(connection, table) if sqlite else 0
    with op.batch_alter_table(table, table_kwargs={"sqlite_autoincrement": True}) as batch:
        yield batch
    if sqlite:
        _set_high_water(connection, table, mark)


def upgrade() -> None:
    op.create_table(
        "surveys",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("project_id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=200), nullable=False),
        sa.Column("date", sa.Date(), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["project_id"],
            ["projects.id"],
            name=op.f("fk_surveys_project_id_projects"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_surveys")),
        sa.UniqueConstraint("project_id", "name", name=op.f("uq_surveys_project_id_name")),
        sqlite_autoincrement=True,
    )
    with _altered("images") as batch:
        batch.add_column(sa.Column("survey_id", sa.Integer(), nullable=True))
        batch.add_column(sa.Column("transect", sa.String(length=200), nullable=True))
        batch.create_index("ix_images_survey_id", ["survey_id"])
        batch.create_foreign_key(
            op.f("fk_images_survey_id_surveys"),
            "surveys",
            ["survey_id"],
            ["id"],
            ondelete="SET NULL",
        )
    with _altered("projects") as batch:
        batch.add_column(
            sa.Column("cover_classes", sa.Boolean(), nullable=False, server_default=sa.false())
        )
        batch.add_column(sa.Column("class_groups", sa.JSON(), nullable=True))


def downgrade() -> None:
    with _altered("projects") as batch:
        batch.drop_column("class_groups")
        batch.drop_column("cover_classes")
    with _altered("images") as batch:
        batch.drop_constraint(op.f("fk_images_survey_id_surveys"), type_="foreignkey")
        batch.drop_index("ix_images_survey_id")
        batch.drop_column("transect")
        batch.drop_column("survey_id")
    op.drop_table("surveys")
