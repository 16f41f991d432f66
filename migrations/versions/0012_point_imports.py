"""Point imports (CoralNet or points CSV): a record per imported file, the code mapping
each project remembers, and the import each imported cell came from.

Revision ID: 0012_point_imports
Revises: 0011_webhooks
Create Date: 2026-12-24 05:30:00
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0012_point_imports"
down_revision: str | None = "0011_webhooks"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "point_imports",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("project_id", sa.Integer(), nullable=False),
        sa.Column("filename", sa.String(length=255), nullable=False),
        sa.Column("format", sa.String(length=16), nullable=False),
        sa.Column("rows", sa.Integer(), nullable=False),
        sa.Column("cells", sa.Integer(), nullable=False),
        sa.Column("problems", sa.Integer(), nullable=False),
        sa.Column("created_by", sa.Integer(), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["project_id"],
            ["projects.id"],
            name=op.f("fk_point_imports_project_id_projects"),
            ondelete="CASCADE",
        ),
        sa.ForeignKeyConstraint(
            ["created_by"],
            ["users.id"],
            name=op.f("fk_point_imports_created_by_users"),
            ondelete="SET NULL",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_point_imports")),
        sqlite_autoincrement=True,
    )
    op.create_index(
        op.f("ix_point_imports_project_id"), "point_imports", ["project_id"], unique=False
    )
    op.create_table(
        "point_code_mappings",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("project_id", sa.Integer(), nullable=False),
        sa.Column("code", sa.String(length=100), nullable=False),
        sa.Column("label", sa.Integer(), nullable=True),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["project_id"],
            ["projects.id"],
            name=op.f("fk_point_code_mappings_project_id_projects"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_point_code_mappings")),
        sa.UniqueConstraint(
            "project_id", "code", name=op.f("uq_point_code_mappings_project_id_code")
        ),
        sqlite_autoincrement=True,
    )
    with op.batch_alter_table("patch_labels") as batch:
        batch.add_column(sa.Column("point_import_id", sa.Integer(), nullable=True))
        batch.create_index(op.f("ix_patch_labels_point_import_id"), ["point_import_id"])
        batch.create_foreign_key(
            op.f("fk_patch_labels_point_import_id_point_imports"),
            "point_imports",
            ["point_import_id"],
            ["id"],
            ondelete="SET NULL",
        )


def downgrade() -> None:
    with op.batch_alter_table("patch_labels") as batch:
        batch.drop_constraint(
            op.f("fk_patch_labels_point_import_id_point_imports"), type_="foreignkey"
        )
        batch.drop_index(op.f("ix_patch_labels_point_import_id"))
        batch.drop_column("point_import_id")
    op.drop_table("point_code_mappings")
    op.drop_index(op.f("ix_point_imports_project_id"), table_name="point_imports")
    op.drop_table("point_imports")
