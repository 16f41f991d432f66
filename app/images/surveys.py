"""Survey structure: a project's sites and surveys (visits), and the rules for naming
them, shared by the metadata CSV, the metadata editor and the API.

Sites are a text on each image (a site is the set of images that name it). Surveys are
rows of their own, so a visit can be renamed or dated once for all its images; a survey
is made the first time an image names it, and a name that is an ISO date
(``2026-03-14``) dates it. A transect is a text on the image, read within its site and
survey.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Iterable

from fastapi import HTTPException
from sqlalchemy import func, select, update
from sqlalchemy.orm import Session

from app.images.models import Image, Survey
from app.images.schemas import SiteRead, SurveyRead

MAX_NAME = 200


def clean_name(value: str, what: str) -> str:
    """A site, survey or transect name, stripped; ValueError says what is wrong."""
    name = value.strip()
    if not name:
        raise ValueError(f"{what} is empty")
    if len(name) > MAX_NAME:
        raise ValueError(f"{what} is longer than {MAX_NAME} characters")
    if any(ord(ch) < 32 for ch in name):
        raise ValueError(f"{what} contains a control character")
    return name


def parse_day(value: str, what: str = "survey_date") -> dt.date:
    """An ISO date (``2026-03-14``); a full date and time gives its date."""
    text = value.strip()
    try:
        return dt.date.fromisoformat(text)
    except ValueError:
        pass
    try:
        return dt.datetime.fromisoformat(text.replace("Z", "+00:00")).date()
    except ValueError:
        raise ValueError(f"{what} is not a date like 2026-03-14: {text[:40]!r}") from None


def date_in_name(name: str) -> dt.date | None:
    """The date a survey's name spells, if it is exactly an ISO date."""
    try:
        return dt.date.fromisoformat(name) if len(name) == 10 else None
    except ValueError:
        return None


def find_survey(session: Session, project_id: int, name: str) -> Survey | None:
    return session.scalar(
        select(Survey).where(Survey.project_id == project_id, Survey.name == name)
    )


def survey_named(
    session: Session, project_id: int, name: str, date: dt.date | None = None
) -> Survey:
    """The project's survey of this name, made (and flushed) when new. A ``date`` that
    disagrees with the survey's own is refused (ValueError); an undated survey takes it."""
    survey = find_survey(session, project_id, name)
    date = date or date_in_name(name)
    if survey is None:
        survey = Survey(project_id=project_id, name=name, date=date)
        session.add(survey)
        session.flush()
        return survey
    if date is not None and survey.date is not None and survey.date != date:
        raise ValueError(
            f"survey {name!r} is dated {survey.date.isoformat()}, not {date.isoformat()}: "
            "change its date on the Surveys list, or name another survey"
        )
    if date is not None and survey.date is None:
        survey.date = date
    return survey


def site_spellings(session: Session, project_id: int) -> dict[str, str]:
    """The project's sites by their folded form (case and spacing ignored)."""
    names = session.scalars(
        select(Image.site).where(Image.project_id == project_id, Image.site.is_not(None)).distinct()
    )
    return {fold(name): name for name in names if name}


def fold(name: str) -> str:
    return " ".join(name.split()).casefold()


def check_site(name: str, known: dict[str, str]) -> None:
    """Refuse a site that is an existing one spelt differently (case or spaces), so one
    place does not become two sites by a typing slip; new names are new sites."""
    spelt = known.get(fold(name))
    if spelt is not None and spelt != name:
        raise ValueError(
            f"site {name!r} is not a known site; did you mean {spelt!r}? "
            "(sites differ only if their names do)"
        )


def list_sites(session: Session, project_id: int) -> list[SiteRead]:
    rows = session.execute(
        select(
            Image.site,
            func.count(Image.id),
            func.count(func.distinct(Image.survey_id)),
            func.count(func.distinct(Image.transect)),
        )
        .where(Image.project_id == project_id)
        .group_by(Image.site)
        .order_by(Image.site)
    ).all()
    return [
        SiteRead(name=site, images=int(n), surveys=int(surveys), transects=int(transects))
        for site, n, surveys, transects in rows
    ]


def rename_site(session: Session, project_id: int, old: str, new: str | None) -> int:
    """Give every image of site ``old`` the site ``new`` (None: no site); merging into
    an existing site is allowed. Returns how many images changed."""
    result = session.execute(
        update(Image)
        .where(Image.project_id == project_id, Image.site == old)
        .values(site=new)
        .execution_options(synchronize_session=False)
    )
    changed = int(getattr(result, "rowcount", 0) or 0)
    if changed == 0:
        raise HTTPException(404, f"no image has the site {old!r}")
    return changed


def list_surveys(session: Session, project_id: int) -> list[SurveyRead]:
    counts = dict(
        session.execute(
            select(Image.survey_id, func.count(Image.id))
            .where(Image.project_id == project_id, Image.survey_id.is_not(None))
            .group_by(Image.survey_id)
        ).all()
    )
    surveys = session.scalars(select(Survey).where(Survey.project_id == project_id)).all()
    ordered = sorted(surveys, key=survey_order)
    return [survey_read(s, int(counts.get(s.id, 0))) for s in ordered]


def survey_order(survey: Survey) -> tuple[int, dt.date, str]:
    """Dated surveys by date, then undated ones by name."""
    return (survey.date is None, survey.date or dt.date.min, survey.name)


def survey_read(survey: Survey, images: int) -> SurveyRead:
    return SurveyRead(id=survey.id, name=survey.name, date=survey.date, images=images)


def get_survey(session: Session, project_id: int, survey_id: int) -> Survey:
    survey = session.get(Survey, survey_id)
    if survey is None or survey.project_id != project_id:
        raise HTTPException(404, f"survey {survey_id} not found in this project")
    return survey


def check_free(session: Session, project_id: int, name: str, survey_id: int | None) -> None:
    other = find_survey(session, project_id, name)
    if other is not None and other.id != survey_id:
        raise HTTPException(409, f"the project already has a survey named {name!r}")


def clear_survey(session: Session, survey: Survey) -> None:
    """Delete a survey; its images stay, in no survey."""
    session.execute(
        update(Image)
        .where(Image.survey_id == survey.id)
        .values(survey_id=None)
        .execution_options(synchronize_session=False)
    )
    session.delete(survey)


def images_by_date(session: Session, project_id: int) -> tuple[int, list[Survey]]:
    """Put every image without a survey but with a capture time (EXIF or CSV) in the
    survey of its day (named ``2026-03-14``); returns how many moved and the surveys."""
    images = session.scalars(
        select(Image).where(
            Image.project_id == project_id,
            Image.survey_id.is_(None),
            Image.taken_at.is_not(None),
        )
    ).all()
    made: dict[dt.date, Survey] = {}
    for image in images:
        assert image.taken_at is not None
        day = image.taken_at.date()
        if day not in made:
            made[day] = survey_named(session, project_id, day.isoformat(), day)
        image.survey_id = made[day].id
    session.flush()
    return len(images), sorted(made.values(), key=survey_order)


def survey_names(session: Session, ids: Iterable[int | None]) -> dict[int, str]:
    wanted = {i for i in ids if i is not None}
    if not wanted:
        return {}
    return dict(session.execute(select(Survey.id, Survey.name).where(Survey.id.in_(wanted))).all())
