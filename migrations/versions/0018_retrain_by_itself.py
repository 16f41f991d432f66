"""A new project retrains by itself after a review batch: the policy gains a threshold
of newly reviewed images, and projects that had no policy of their own keep training by
hand, as they did so far (the new default is for projects made from now on). Label
events are indexed by project and time: the thresholds count what changed since a
training started, on every save and every status read.

Revision ID: 0018_retrain_by_itself
Revises: 0017_surveys
Create Date: 2026-12-24 10:40:00
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0018_retrain_by_itself"
down_revision: str | None = "0017_surveys"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

# The defaults at this revision (migrations do not import the app, whose code moves on).
_KEPT = {
    "mode": "manual",
    "frozen": False,
    "min_new_cells": 200,
    "min_new_image_labels": 50,
    "min_new_reviewed_images": 5,
    "kinds": ["seafeats", "seaclip"],
    "train_params": {},
    "held_out_share": 0.2,
    "auto_promote": True,
    "promote_margin_f1_points": 1.0,
    "last_trigger": {},
}


def upgrade() -> None:
    with op.batch_alter_table("retraining_policies") as batch:
        batch.add_column(
            sa.Column("min_new_reviewed_images", sa.Integer(), nullable=False, server_default="5")
        )
    op.create_index(
        "ix_label_events_project_id_created_at", "label_events", ["project_id", "created_at"]
    )
    connection = op.get_bind()
    policies = sa.table(
        "retraining_policies",
        sa.column("project_id", sa.Integer),
        *(
            sa.column(name)
            for name in _KEPT
            if name not in ("kinds", "train_params", "last_trigger")
        ),
        sa.column("kinds", sa.JSON),
        sa.column("train_params", sa.JSON),
        sa.column("last_trigger", sa.JSON),
        sa.column("updated_at", sa.DateTime(timezone=True)),
    )
    projects = sa.table("projects", sa.column("id", sa.Integer))
    have = sa.select(policies.c.project_id)
    missing = connection.execute(
        sa.select(projects.c.id).where(projects.c.id.not_in(have))
    ).scalars()
    now = dt.datetime.now(dt.UTC)
    rows = [{"project_id": pid, **_KEPT, "updated_at": now} for pid in missing]
    if rows:
        connection.execute(policies.insert(), rows)


def downgrade() -> None:
    op.drop_index("ix_label_events_project_id_created_at", table_name="label_events")
    with op.batch_alter_table("retraining_policies") as batch:
        batch.drop_column("min_new_reviewed_images")
