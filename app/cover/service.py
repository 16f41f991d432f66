"""The cover report of a project: its export records (reviewed cells where present,
else the serving model's predictions) through ``app.cover.report``."""

from __future__ import annotations

from collections.abc import Sequence

from fastapi import HTTPException
from sqlalchemy.orm import Session

from app.cover import report
from app.cover.schemas import CoverReport, Level, SurveyDifference
from app.exports import service as exports
from app.projects.models import Project
from app.serving.service import serving


def _prepared(session: Session, project: Project) -> tuple[exports.ExportProject, report.Prepared]:
    plain = exports.export_project(project)
    records = exports.iter_records(session, plain, serving(session, project.id).version)
    return plain, report.prepare(plain, records)


def cover_report(session: Session, project: Project, levels: Sequence[Level]) -> CoverReport:
    plain, prepared = _prepared(session, project)
    return report.build(plain, prepared, levels, cover_classes=project.cover_classes)


def survey_difference(
    session: Session, project: Project, site: str, first: str, second: str
) -> SurveyDifference:
    if first == second:
        raise HTTPException(422, "choose two different surveys to compare")
    plain, prepared = _prepared(session, project)
    found = report.survey_difference(
        plain, prepared, site, first, second, cover_classes=project.cover_classes
    )
    if found is None:
        raise HTTPException(
            404,
            f"site {site!r} has no image with cover in survey {first!r} or in {second!r}",
        )
    return found
