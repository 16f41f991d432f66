"""Projects may allow an "Unclassified" cell label for cells a fish or the frame hides.

Revision ID: 0007_unclassified_cells
Revises: 0006_account_security
Create Date: 2026-12-17 15:00:00
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0007_unclassified_cells"
down_revision: str | None = "0006_account_security"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("projects") as batch:
        batch.add_column(
            sa.Column("unclassified_cells", sa.Boolean(), nullable=False, server_default=sa.false())
        )


def downgrade() -> None:
    with op.batch_alter_table("projects") as batch:
        batch.drop_column("unclassified_cells")
