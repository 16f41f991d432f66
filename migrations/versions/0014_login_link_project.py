"""A sign-in link remembers the project its invitation was for, so the person who uses
it lands in that project once their password is set.

Revision ID: 0014_login_link_project
Revises: 0013_ids_never_reused
Create Date: 2026-12-24 08:30:00
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0014_login_link_project"
down_revision: str | None = "0013_ids_never_reused"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("login_links") as batch:
        batch.add_column(sa.Column("project_id", sa.Integer(), nullable=True))
        batch.create_foreign_key(
            op.f("fk_login_links_project_id_projects"),
            "projects",
            ["project_id"],
            ["id"],
            ondelete="SET NULL",
        )


def downgrade() -> None:
    with op.batch_alter_table("login_links") as batch:
        batch.drop_constraint(op.f("fk_login_links_project_id_projects"), type_="foreignkey")
        batch.drop_column("project_id")
