"""Point annotations as cell labels: preview a CoralNet export or points CSV against a
project, then import it with the code mapping the user confirmed.

Both steps read the same file the same way (``app.imports.points``); the preview
stores nothing, the import writes every good row's cell in one transaction (a file
refused as a whole, a bad mapping or a concurrent change stores nothing at all),
remembers the mapping for the project, and runs the retraining hook as a review does.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from fastapi import HTTPException
from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.auth.models import User
from app.config import Settings
from app.errors import ProblemError
from app.flows.retrain_trigger import on_labels_changed
from app.images.models import Image
from app.imports import point_records
from app.imports.point_schemas import (
    CellNoteRead,
    CodeRead,
    PointFileRead,
    PointImportResult,
    PointProblemRead,
)
from app.imports.point_votes import CellNote, vote_cells
from app.imports.points import (
    MAX_CODE_LENGTH,
    MAX_REPORTED_PROBLEMS,
    Coordinates,
    ImageInfo,
    LocatedPoint,
    ParsedFile,
    RowProblem,
    code_counts,
    image_index,
    locate_points,
    parse_points,
    problem_summary,
)
from app.labels import service as labels_service
from app.labels.models import UNCLASSIFIED, UNCLASSIFIED_NAME
from app.labels.schemas import LabelValue
from app.projects.models import Project

SKIP = "skip"
MAX_MAPPING_CODES = 10_000


@dataclass
class _Read:
    parsed: ParsedFile
    located: list[LocatedPoint]
    problems: list[RowProblem]
    names: dict[int, str]  # image id -> its name, for reports


def _project_images(session: Session, project_id: int) -> list[ImageInfo]:
    rows = session.execute(
        select(Image.id, Image.original_filename, Image.folder, Image.width, Image.height).where(
            Image.project_id == project_id
        )
    )
    return [ImageInfo(i, name, folder, w, h) for i, name, folder, w, h in rows]


def _read(session: Session, project: Project, data: bytes, coordinates: Coordinates) -> _Read:
    parsed = parse_points(data, coordinates)
    images = _project_images(session, project.id)
    located, problems = locate_points(
        parsed, image_index(images), project.grid_rows, project.grid_cols
    )
    names = {image.id: image.filename for image in images}
    return _Read(parsed, located, [*parsed.problems, *problems], names)


def label_name(project: Project, label: int | None) -> str:
    if label is None:
        return SKIP
    return UNCLASSIFIED_NAME if label == UNCLASSIFIED else project.class_names[label]


def suggested_label(
    project: Project, code: str, remembered: Mapping[str, int | None]
) -> int | None:
    """The remembered choice (if it still fits the project), else the class of the same
    name (case ignored), else Unclassified by name where allowed, else skip."""
    if code in remembered:
        label = remembered[code]
        if label is None or 0 <= label < len(project.class_names):
            return label
        if label == UNCLASSIFIED and project.unclassified_cells:
            return label
    folded = {name.casefold(): index for index, name in enumerate(project.class_names)}
    if code.casefold() in folded:
        return folded[code.casefold()]
    if project.unclassified_cells and code.casefold() == UNCLASSIFIED_NAME.casefold():
        return UNCLASSIFIED
    return None


def _file_read(
    project: Project, filename: str, read: _Read, codes: list[CodeRead]
) -> PointFileRead:
    problems = sorted(read.problems, key=lambda p: p.line)
    return PointFileRead(
        filename=filename,
        format=read.parsed.format,
        delimiter=read.parsed.delimiter,
        coordinates=read.parsed.coordinates,
        rows=read.parsed.rows,
        points=len(read.located),
        images=len({point.image_id for point in read.located}),
        codes=codes,
        classes=list(project.class_names),
        unclassified_allowed=project.unclassified_cells,
        ignored_columns=read.parsed.ignored_columns,
        problems=[
            PointProblemRead(line=p.line, problem=p.problem, image=p.image)
            for p in problems[:MAX_REPORTED_PROBLEMS]
        ],
        problems_total=len(problems),
        problem_kinds=problem_summary(problems),
    )


def _codes(
    project: Project,
    read: _Read,
    mapping: Mapping[str, int | None],
    remembered: Mapping[str, int | None],
) -> list[CodeRead]:
    return [
        CodeRead(
            code=code,
            points=count,
            label=mapping.get(code),
            label_name=label_name(project, mapping.get(code)),
            remembered=code in remembered,
        )
        for code, count in sorted(code_counts(read.located).items(), key=lambda kv: (-kv[1], kv[0]))
    ]


def preview(
    session: Session, project: Project, filename: str, data: bytes, coordinates: Coordinates
) -> PointFileRead:
    """What the file holds and the mapping to confirm; stores nothing."""
    read = _read(session, project, data, coordinates)
    remembered = point_records.remembered_mapping(session, project.id)
    suggested = {
        code: suggested_label(project, code, remembered) for code in code_counts(read.located)
    }
    return _file_read(project, filename, read, _codes(project, read, suggested, remembered))


def resolve_mapping(
    project: Project, raw: Mapping[str, LabelValue | None]
) -> dict[str, int | None]:
    """code -> class index / -1 / None from what the client sent; 422 when a target is
    neither a class, Unclassified (where allowed) nor skip."""
    if len(raw) > MAX_MAPPING_CODES:
        raise HTTPException(422, f"the mapping names more than {MAX_MAPPING_CODES:,} codes")
    resolved: dict[str, int | None] = {}
    for code, value in raw.items():
        if not code or len(code) > MAX_CODE_LENGTH:
            raise HTTPException(422, f"mapping codes are 1 to {MAX_CODE_LENGTH} characters")
        if value is None or (isinstance(value, str) and value.strip().casefold() == SKIP):
            resolved[code] = None
            continue
        try:
            resolved[code] = labels_service.resolve_cell_label(project, value)
        except HTTPException as exc:
            raise HTTPException(422, f"mapping for {code[:40]!r}: {exc.detail}") from None
    return resolved


def _note(project: Project, names: Mapping[int, str], note: CellNote) -> CellNoteRead:
    return CellNoteRead(
        image_id=note.image_id,
        image=names.get(note.image_id, str(note.image_id)),
        row=note.row,
        col=note.col,
        votes={label_name(project, label): count for label, count in note.votes.items()},
        lines=note.lines[:50],
        label=label_name(project, note.label) if note.label is not None else None,
    )


def import_points(
    session: Session,
    project: Project,
    user: User,
    filename: str,
    data: bytes,
    raw_mapping: Mapping[str, LabelValue | None],
    settings: Settings,
    *,
    coordinates: Coordinates = "auto",
    replace_reviewed: bool = False,
) -> PointImportResult:
    """Store the good rows' cells, remember the mapping; report everything left out."""
    mapping = resolve_mapping(project, raw_mapping)
    read = _read(session, project, data, coordinates)
    votes = vote_cells(read.located, mapping)
    read.problems.extend(votes.problems)
    record = point_records.record_import(
        session,
        project.id,
        user.id,
        filename=filename,
        format=read.parsed.format,
        rows=read.parsed.rows,
    )
    try:
        written = labels_service.import_cells(
            session,
            project,
            votes.cells,
            user,
            point_import_id=record.id,
            replace_reviewed=replace_reviewed,
        )
        used = {code for code in code_counts(read.located) if code in mapping}
        point_records.remember_mapping(session, project.id, {c: mapping[c] for c in used})
        record.cells, record.problems = written.stored, len(read.problems)
        session.commit()
    except IntegrityError:
        session.rollback()
        raise ProblemError(
            409,
            "cells of these images changed while the import ran; nothing was stored, "
            "import the file again",
        ) from None
    started = on_labels_changed(session, project, settings, user.id) if written.stored else {}
    remembered = point_records.remembered_mapping(session, project.id)
    base = _file_read(project, filename, read, _codes(project, read, mapping, remembered))
    return PointImportResult(
        **base.model_dump(),
        import_id=record.id,
        cells_stored=written.stored,
        cells_unchanged=written.unchanged,
        cells_kept=written.kept,
        images_changed=len(written.images),
        points_used=votes.voting_points,
        points_skipped=votes.skipped_points,
        conflicts=[_note(project, read.names, n) for n in votes.conflicts[:MAX_REPORTED_PROBLEMS]],
        ties=[_note(project, read.names, n) for n in votes.ties[:MAX_REPORTED_PROBLEMS]],
        conflicts_total=len(votes.conflicts),
        ties_total=len(votes.ties),
        trainings_started=started,
    )
