"""Jobs carry a digest of their inputs, so finding a queued twin is one indexed lookup.

Only queued and running jobs are given one: finished jobs are never looked up by it.

Revision ID: 0009_job_inputs_key
Revises: 0008_image_folder
Create Date: 2026-12-18 04:30:00
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0009_job_inputs_key"
down_revision: str | None = "0008_image_folder"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

INDEX = "ix_jobs_project_id_kind_inputs_key"


def _key(inputs: object) -> str:
    # The same digest as app.jobs.models.inputs_key at this revision (migrations do
    # not import the app, whose code moves on).
    text = json.dumps(inputs or {}, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def upgrade() -> None:
    with op.batch_alter_table("jobs") as batch:
        batch.add_column(sa.Column("inputs_key", sa.String(64), nullable=True))
        batch.create_index(INDEX, ["project_id", "kind", "inputs_key"])
    jobs = sa.table(
        "jobs",
        sa.column("id", sa.Integer),
        sa.column("state", sa.String),
        sa.column("inputs", sa.JSON),
        sa.column("inputs_key", sa.String),
    )
    connection = op.get_bind()
    active = connection.execute(
        sa.select(jobs.c.id, jobs.c.inputs).where(jobs.c.state.in_(("queued", "running")))
    ).all()
    for job_id, inputs in active:
        connection.execute(
            sa.update(jobs).where(jobs.c.id == job_id).values(inputs_key=_key(inputs))
        )


def downgrade() -> None:
    with op.batch_alter_table("jobs") as batch:
        batch.drop_index(INDEX)
        batch.drop_column("inputs_key")
