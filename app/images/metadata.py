"""The metadata CSV sent beside uploaded images: site, survey, transect, position, depth
and time per file.

Rows are matched to images by file name (the request's own files first, then a
single earlier image of that name in the project); each row that cannot be applied
is reported with its line and reason, and the rest are applied. A row is applied whole
or not at all: every value is checked (a site spelt like a known one, a malformed date,
a survey dated otherwise) before anything of it is stored.
"""

from __future__ import annotations

import csv
import datetime as dt
import io
import math
from collections.abc import Mapping, Sequence
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.images import surveys
from app.images.filenames import sanitise_filename
from app.images.models import Image
from app.images.schemas import FileOutcome, MetadataProblem, MetadataReport
from app.multipart import BodyRefused

MAX_METADATA_BYTES = 10 * 1024 * 1024
METADATA_COLUMNS = (
    "filename",
    "site",
    "survey",
    "survey_date",
    "transect",
    "latitude",
    "longitude",
    "depth",
    "taken_at",
)


class MetadataSink:
    """Collects the metadata part's bytes, at most MAX_METADATA_BYTES of them."""

    def __init__(self, into: bytearray) -> None:
        self.into = into

    def data(self, chunk: memoryview) -> None:
        if len(self.into) + len(chunk) > MAX_METADATA_BYTES:
            raise BodyRefused(413, f"metadata CSV exceeds {MAX_METADATA_BYTES:,} bytes")
        self.into += chunk

    def end(self) -> None:
        return None


def apply_metadata(
    session: Session, project_id: int, csv_bytes: bytes, outcomes: Sequence[FileOutcome]
) -> MetadataReport:
    """Apply a metadata CSV to the images of ``outcomes`` (stored or duplicate) and to
    images of the project uploaded earlier, matched by file name; commits."""
    problems: list[MetadataProblem] = []
    try:
        text = csv_bytes.decode("utf-8-sig")
    except UnicodeDecodeError:
        return MetadataReport(
            rows=0, matched=0, problems=[MetadataProblem(line=0, problem="not UTF-8 text")]
        )
    reader = csv.DictReader(io.StringIO(text, newline=""))
    try:
        # Read in full first: a row the csv module cannot parse refuses the CSV
        # before any of it is applied.
        parsed = [(reader.line_num, raw) for raw in reader]
    except csv.Error as exc:
        return MetadataReport(
            rows=0,
            matched=0,
            problems=[MetadataProblem(line=reader.line_num, problem=f"not a CSV: {exc}")],
        )
    if reader.fieldnames is None:
        return MetadataReport(rows=0, matched=0, problems=[])
    columns = {name: (name or "").strip().lower() for name in reader.fieldnames}
    if "filename" not in columns.values():
        return MetadataReport(
            rows=0,
            matched=0,
            problems=[MetadataProblem(line=1, problem="no 'filename' column")],
        )
    unknown = sorted(set(columns.values()) - set(METADATA_COLUMNS) - {""})
    if unknown:
        problems.append(
            MetadataProblem(line=1, problem=f"ignored unknown columns: {', '.join(unknown)}")
        )
    by_name = {
        o.filename: o.image_id
        for o in outcomes
        if o.image_id is not None and o.status in ("stored", "duplicate")
    }
    rows = 0
    matched: list[int] = []
    seen: set[str] = set()
    sites = surveys.site_spellings(session, project_id)
    for line, raw in parsed:
        rows += 1
        row = {columns[k]: (v or "").strip() for k, v in raw.items() if k in columns}
        filename = sanitise_filename(row.get("filename", ""))
        if filename in seen:
            problems.append(
                MetadataProblem(
                    line=line, filename=filename, problem="filename listed more than once"
                )
            )
            continue
        seen.add(filename)
        image = _match(session, project_id, filename, by_name)
        if image is None:
            problems.append(
                MetadataProblem(line=line, filename=filename, problem="no image with this filename")
            )
            continue
        try:
            values = parse_metadata_row(row)
            if "site" in values:
                surveys.check_site(values["site"], sites)
            _place_in_survey(session, project_id, values)
        except ValueError as exc:
            problems.append(MetadataProblem(line=line, filename=filename, problem=str(exc)))
            continue
        for key, value in values.items():
            setattr(image, key, value)
        if "site" in values:
            sites.setdefault(surveys.fold(values["site"]), values["site"])
        matched.append(line)
    session.commit()
    return MetadataReport(rows=rows, matched=len(matched), matched_lines=matched, problems=problems)


def _place_in_survey(session: Session, project_id: int, values: dict[str, Any]) -> None:
    """Turn a row's survey name and date into its survey id (the survey made when new,
    named by its date when only the date is given); the last check of a row, so a
    refused row makes no survey."""
    name = values.pop("survey", None)
    day = values.pop("survey_date", None)
    if name is None and day is None:
        return
    values["survey_id"] = surveys.survey_named(session, project_id, name or day.isoformat(), day).id


def _match(
    session: Session, project_id: int, filename: str, by_name: Mapping[str, int | None]
) -> Image | None:
    image_id = by_name.get(filename)
    if image_id is not None:
        return session.get(Image, image_id)
    # Not in this request: an image uploaded earlier, if exactly one has that name.
    found = session.scalars(
        select(Image)
        .where(Image.project_id == project_id, Image.original_filename == filename)
        .limit(2)
    ).all()
    return found[0] if len(found) == 1 else None


def _number(value: str, name: str, low: float, high: float) -> float:
    try:
        number = float(value)
    except ValueError:
        raise ValueError(f"{name} is not a number: {value[:40]!r}") from None
    if not math.isfinite(number) or not low <= number <= high:
        raise ValueError(f"{name} {number} is outside {low}..{high}")
    return number


def parse_metadata_row(row: dict[str, str]) -> dict[str, Any]:
    """The metadata values present in one CSV row; raises ValueError with the reason."""
    values: dict[str, Any] = {}
    if any("\x00" in value for value in row.values()):
        raise ValueError("contains a NUL byte")
    for key in ("site", "survey", "transect"):
        if row.get(key):
            values[key] = surveys.clean_name(row[key], key)
    if row.get("survey_date"):
        values["survey_date"] = surveys.parse_day(row["survey_date"])
    if row.get("latitude"):
        values["latitude"] = _number(row["latitude"], "latitude", -90, 90)
    if row.get("longitude"):
        values["longitude"] = _number(row["longitude"], "longitude", -180, 180)
    if row.get("depth"):
        values["depth"] = _number(row["depth"], "depth", -12000, 12000)
    if row.get("taken_at"):
        try:
            taken = dt.datetime.fromisoformat(row["taken_at"].replace("Z", "+00:00"))
        except ValueError:
            raise ValueError(
                f"taken_at is not an ISO 8601 date/time: {row['taken_at'][:40]!r}"
            ) from None
        values["taken_at"] = taken if taken.tzinfo else taken.replace(tzinfo=dt.UTC)
    return values
