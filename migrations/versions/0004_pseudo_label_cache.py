"""CLIP pseudo-labels cached per image content and labelling setup.

Revision ID: 0004_pseudo_label_cache
Revises: 0003_retraining
Create Date: 2026-12-13 13:15:00
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0004_pseudo_label_cache"
down_revision: str | None = "0003_retraining"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "pseudo_label_cache",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("sha256", sa.String(length=64), nullable=False),
        sa.Column("fingerprint", sa.String(length=64), nullable=False),
        sa.Column("cells", sa.JSON(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_pseudo_label_cache")),
        sa.UniqueConstraint(
            "sha256", "fingerprint", name=op.f("uq_pseudo_label_cache_sha256_fingerprint")
        ),
    )


def downgrade() -> None:
    op.drop_table("pseudo_label_cache")
