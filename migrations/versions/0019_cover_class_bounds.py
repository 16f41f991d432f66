"""A project's cover-class scale: the percent edges its cover classes are binned by
(null keeps the default 0-5, 5-25, 25-50, 50-75, 75-100 % scale every project had).

Revision ID: 0019_cover_class_bounds
Revises: 0018_retrain_by_itself
Create Date: 2026-12-24 11:30:00
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0019_cover_class_bounds"
down_revision: str | None = "0018_retrain_by_itself"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("projects") as batch:
        batch.add_column(sa.Column("cover_class_bounds", sa.JSON(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("projects") as batch:
        batch.drop_column("cover_class_bounds")
