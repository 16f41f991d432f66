"""Many surveys renamed or dated at once (the Surveys list's one save), checked whole
before any of it is stored; and how many images still lack a site, survey or transect.

A batch is applied whole or not at all: every row is checked (the survey is this
project's, the name is sane and free, the date is a date) and each problem is reported
with its row, so a person fixing a dozen visits sees every slip at once.
"""

from __future__ import annotations

import datetime as dt
import secrets
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.errors import ProblemError
from app.images import surveys
from app.images.models import Image, Survey
from app.images.schemas import SurveyChange, Unplaced


@dataclass
class _Planned:
    survey: Survey
    name: str
    date: dt.date | None


def _unknown(session: Session, project_id: int, changes: Sequence[SurveyChange]) -> None:
    """404 naming every id that is not a survey of this project (another project's
    surveys read as unknown, as everywhere else)."""
    ids = {c.id for c in changes}
    found = set(
        session.scalars(
            select(Survey.id).where(Survey.project_id == project_id, Survey.id.in_(ids))
        )
    )
    missing = [(row, c.id) for row, c in enumerate(changes, 1) if c.id not in found]
    if missing:
        raise ProblemError(
            404,
            "no such survey in this project: "
            + ", ".join(f"row {row} (survey {sid})" for row, sid in missing)
            + "; nothing was saved",
            errors=[{"row": row, "id": sid, "problem": "no such survey"} for row, sid in missing],
        )


def _plan_row(change: SurveyChange, survey: Survey) -> _Planned:
    """The survey's name and date after this row; ValueError says what is wrong."""
    given = change.model_fields_set
    name = survey.name
    if "name" in given:
        if change.name is None:
            raise ValueError("a survey needs a name")
        name = surveys.clean_name(change.name, "name")
    date = survey.date
    if "date" in given:
        date = surveys.parse_day(change.date, "date") if change.date else None
    return _Planned(survey, name, date)


def _check_names(session: Session, project_id: int, planned: dict[int, _Planned]) -> list[str]:
    """One problem per row whose new name another survey has, after the whole batch."""
    stored = session.execute(select(Survey.id, Survey.name).where(Survey.project_id == project_id))
    final = {sid: name for sid, name in stored}
    final.update({sid: p.name for sid, p in planned.items()})
    holders: dict[str, list[int]] = {}
    for sid, name in final.items():
        holders.setdefault(name, []).append(sid)
    return [name for name, ids in holders.items() if len(ids) > 1]


def edit_surveys(session: Session, project_id: int, changes: Sequence[SurveyChange]) -> int:
    """Apply ``changes`` (renames and dates) whole, or raise a 404/422 problem with one
    message per refused row and store nothing. Returns how many surveys changed; the
    caller commits."""
    _unknown(session, project_id, changes)
    problems: list[dict[str, Any]] = []
    planned: dict[int, _Planned] = {}
    rows: dict[int, int] = {}
    for row, change in enumerate(changes, 1):
        if change.id in planned:
            problems.append({"row": row, "id": change.id, "problem": "survey listed twice"})
            continue
        survey = session.get(Survey, change.id)
        assert survey is not None  # checked by _unknown
        try:
            planned[change.id] = _plan_row(change, survey)
            rows[change.id] = row
        except ValueError as exc:
            problems.append({"row": row, "id": change.id, "problem": str(exc)})
    for name in _check_names(session, project_id, planned):
        for sid, plan in planned.items():
            if plan.name == name and plan.name != plan.survey.name:
                problems.append(
                    {
                        "row": rows[sid],
                        "id": sid,
                        "problem": f"another survey is already named {name!r}",
                    }
                )
    if problems:
        problems.sort(key=lambda p: p["row"])
        raise ProblemError(
            422,
            "; ".join(f"row {p['row']}: {p['problem']}" for p in problems) + "; nothing was saved",
            errors=problems,
        )
    changed = [p for p in planned.values() if (p.name, p.date) != (p.survey.name, p.survey.date)]
    # Names move in two steps, so a swap (A to B, B to A) never holds a name twice.
    renamed = [p for p in changed if p.name != p.survey.name]
    for p in renamed:
        p.survey.name = f"(renaming {p.survey.id} {secrets.token_hex(8)})"
    session.flush()
    for p in changed:
        p.survey.name, p.survey.date = p.name, p.date
    session.flush()
    return len(changed)


def unplaced(session: Session, project_id: int) -> Unplaced:
    def count(*where: Any) -> int:
        query = select(func.count(Image.id)).where(Image.project_id == project_id, *where)
        return int(session.scalar(query) or 0)

    return Unplaced(
        images=count(),
        no_site=count(Image.site.is_(None)),
        no_survey=count(Image.survey_id.is_(None)),
        no_transect=count(Image.transect.is_(None)),
    )
