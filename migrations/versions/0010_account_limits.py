"""Users may be allowed to create projects; login links say whether they sign in.

Nobody is allowed at first: site admins (who always may) choose whom to allow.

Revision ID: 0010_account_limits
Revises: 0009_job_inputs_key
Create Date: 2026-12-24 05:20:00
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0010_account_limits"
down_revision: str | None = "0009_job_inputs_key"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("users") as batch:
        # A constant default (not sa.false()), so that SQLite adds the column in place:
        # rebuilding users would drop the table, and its foreign keys' ON DELETE CASCADE
        # would empty memberships, tokens, sessions and links with it.
        batch.add_column(
            sa.Column("may_create_projects", sa.Boolean(), nullable=False, server_default="0")
        )
    with op.batch_alter_table("login_links") as batch:
        batch.add_column(
            sa.Column("purpose", sa.String(20), nullable=False, server_default="sign_in")
        )


def downgrade() -> None:
    with op.batch_alter_table("login_links") as batch:
        batch.drop_column("purpose")
    with op.batch_alter_table("users") as batch:
        batch.drop_column("may_create_projects")
