"""Images say why they cannot be mapped: too small for the project's grid, or a stored
file that does not decode. Photos already stored that are smaller than their project's
grid are marked now, so their predict jobs and progress counts leave them out.

Revision ID: 0016_unmappable_images
Revises: 0015_prediction_novelty
Create Date: 2026-12-24 08:30:00
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0016_unmappable_images"
down_revision: str | None = "0015_prediction_novelty"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def _too_small(width: int, height: int, rows: int, cols: int) -> str:
    # The wording of app.images.mappable at this revision (migrations do not import the
    # app, whose code moves on).
    return (
        f"Too small to map: {width}x{height} px, but the grid of {rows} rows x {cols} "
        f"columns needs at least {cols}x{rows} px (a pixel per cell). "
        "Upload the full-size photo."
    )


def upgrade() -> None:
    with op.batch_alter_table("images") as batch:
        batch.add_column(sa.Column("unmappable", sa.String(16), nullable=True))
        batch.add_column(sa.Column("unmappable_reason", sa.String(300), nullable=True))
    connection = op.get_bind()
    images = sa.table(
        "images",
        sa.column("id", sa.Integer),
        sa.column("project_id", sa.Integer),
        sa.column("width", sa.Integer),
        sa.column("height", sa.Integer),
        sa.column("unmappable", sa.String),
        sa.column("unmappable_reason", sa.String),
    )
    projects = sa.table(
        "projects",
        sa.column("id", sa.Integer),
        sa.column("grid_rows", sa.Integer),
        sa.column("grid_cols", sa.Integer),
    )
    small = connection.execute(
        sa.select(
            images.c.id, images.c.width, images.c.height, projects.c.grid_rows, projects.c.grid_cols
        )
        .join(projects, projects.c.id == images.c.project_id)
        .where(
            sa.or_(images.c.width < projects.c.grid_cols, images.c.height < projects.c.grid_rows)
        )
    ).all()
    for image_id, width, height, rows, cols in small:
        connection.execute(
            sa.update(images)
            .where(images.c.id == image_id)
            .values(unmappable="too_small", unmappable_reason=_too_small(width, height, rows, cols))
        )


def _sequence_mark(connection: sa.Connection) -> int | None:
    """SQLite's high-water mark of image ids, None elsewhere (PostgreSQL's sequence
    survives a table change)."""
    if connection.dialect.name != "sqlite":
        return None
    mark = connection.execute(
        sa.text("SELECT seq FROM sqlite_sequence WHERE name = 'images'")
    ).scalar()
    largest = connection.execute(sa.text("SELECT MAX(id) FROM images")).scalar()
    return max(int(mark or 0), int(largest or 0))


def downgrade() -> None:
    # Dropping a column rebuilds the table on SQLite: it keeps AUTOINCREMENT and its
    # high-water mark, so an id freed before the downgrade is still never reused.
    connection = op.get_bind()
    mark = _sequence_mark(connection)
    with op.batch_alter_table("images", table_kwargs={"sqlite_autoincrement": True}) as batch:
        batch.drop_column("unmappable_reason")
        batch.drop_column("unmappable")
    if mark:
        connection.execute(
            sa.text("UPDATE sqlite_sequence SET seq = :mark WHERE name = 'images'"),
            {"mark": mark},
        )
