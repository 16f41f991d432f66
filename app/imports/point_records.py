"""The point-import domain's records: the code mapping a project remembers and one
record per imported file."""

from __future__ import annotations

from collections.abc import Mapping

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.db import utcnow
from app.imports.models import PointCodeMapping, PointImport


def remembered_mapping(session: Session, project_id: int) -> dict[str, int | None]:
    """code -> class index, -1 (Unclassified) or None (skip), as last chosen."""
    rows = session.execute(
        select(PointCodeMapping.code, PointCodeMapping.label).where(
            PointCodeMapping.project_id == project_id
        )
    )
    return {code: label for code, label in rows}


def remember_mapping(session: Session, project_id: int, mapping: Mapping[str, int | None]) -> None:
    """Keep ``mapping`` for the project's next import (codes not in it stay as they were)."""
    existing = {
        row.code: row
        for row in session.scalars(
            select(PointCodeMapping).where(
                PointCodeMapping.project_id == project_id,
                PointCodeMapping.code.in_(list(mapping)),
            )
        )
    }
    now = utcnow()
    for code, label in mapping.items():
        row = existing.get(code)
        if row is None:
            session.add(PointCodeMapping(project_id=project_id, code=code, label=label))
        elif row.label != label:
            row.label, row.updated_at = label, now
    session.flush()


def record_import(
    session: Session,
    project_id: int,
    user_id: int | None,
    *,
    filename: str,
    format: str,
    rows: int,
) -> PointImport:
    """The import's record (its id goes on every cell it writes); counts filled later."""
    record = PointImport(
        project_id=project_id,
        filename=filename[:255],
        format=format,
        rows=rows,
        cells=0,
        problems=0,
        created_by=user_id,
    )
    session.add(record)
    session.flush()
    return record
