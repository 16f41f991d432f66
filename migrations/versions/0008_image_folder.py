"""Images remember the folder they were uploaded from, to tell same-named files apart.

Revision ID: 0008_image_folder
Revises: 0007_unclassified_cells
Create Date: 2026-12-17 16:30:00
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0008_image_folder"
down_revision: str | None = "0007_unclassified_cells"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("images") as batch:
        batch.add_column(sa.Column("folder", sa.String(255), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("images") as batch:
        batch.drop_column("folder")
