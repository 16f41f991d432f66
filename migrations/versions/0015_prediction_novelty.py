"""Stored predictions keep how unlike the model's training photos their image is.

Revision ID: 0015_prediction_novelty
Revises: 0014_login_link_project
Create Date: 2026-12-24 08:50:00
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0015_prediction_novelty"
down_revision: str | None = "0014_login_link_project"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    # Nullable: predictions stored before have no measure (the answer is "unknown").
    with op.batch_alter_table("predictions") as batch:
        batch.add_column(sa.Column("novelty", sa.JSON(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("predictions") as batch:
        batch.drop_column("novelty")
