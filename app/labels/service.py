"""Image labels, patch labels with optimistic concurrency, and the audit trail.

Every change writes a LabelEvent in the same transaction as the change itself.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from fastapi import HTTPException
from sqlalchemy import insert, select, update
from sqlalchemy.orm import Session

from app.auth.models import User
from app.db import utcnow
from app.errors import ProblemError
from app.images.models import Image
from app.labels.models import (
    UNCLASSIFIED,
    UNCLASSIFIED_NAME,
    ImageLabel,
    LabelEvent,
    LabelSource,
    PatchLabel,
)
from app.labels.schemas import (
    BulkImageLabelItem,
    BulkImageLabelsResult,
    CellRead,
    CellsState,
    CellsWrite,
    ImageLabelRead,
    LabelValue,
)
from app.modelversions.models import ModelVersion
from app.projects.models import Project


def resolve_label(project: Project, value: LabelValue) -> int:
    """A class index from an index or a (case-insensitive) class name; 422 otherwise."""
    names = project.class_names
    text = value.strip() if isinstance(value, str) else ""
    # ASCII digits only: "²".isdigit() is true but int("²") fails.
    if isinstance(value, int) or (text.isascii() and text.isdigit()):
        index = int(value)
        if 0 <= index < len(names):
            return index
        raise HTTPException(422, f"label {index} is not a class index (0..{len(names) - 1})")
    folded = {name.casefold(): i for i, name in enumerate(names)}
    index_or_none = folded.get(str(value).strip().casefold())
    if index_or_none is None:
        shown = str(value)[:60]
        raise HTTPException(422, f"unknown class {shown!r}; classes are {', '.join(names)}")
    return index_or_none


def resolve_cell_label(project: Project, value: LabelValue) -> int:
    """A cell's label: a class (as ``resolve_label``) or, where the project allows it,
    UNCLASSIFIED given as -1 or "Unclassified"; 422 otherwise."""
    text = value.strip().casefold() if isinstance(value, str) else None
    if value == UNCLASSIFIED or text in ("-1", UNCLASSIFIED_NAME.casefold()):
        if not project.unclassified_cells:
            raise HTTPException(
                422,
                "this project has no Unclassified cell label; a project admin can allow "
                "it in the project's settings (unclassified_cells)",
            )
        return UNCLASSIFIED
    return resolve_label(project, value)


def _label_read(project: Project, image_id: int, row: ImageLabel | None) -> ImageLabelRead:
    label = row.label if row is not None else None
    return ImageLabelRead(
        image_id=image_id,
        label=label,
        label_name=project.class_names[label] if label is not None else None,
        set_by=row.set_by if row is not None else None,
        set_at=row.set_at if row is not None else None,
    )


def get_image_label(session: Session, project: Project, image: Image) -> ImageLabelRead:
    row = session.scalar(select(ImageLabel).where(ImageLabel.image_id == image.id))
    return _label_read(project, image.id, row)


def _set_image_label(
    session: Session, project: Project, image_id: int, label: int | None, user: User
) -> tuple[bool, ImageLabel | None]:
    row = session.scalar(select(ImageLabel).where(ImageLabel.image_id == image_id))
    old = row.label if row is not None else None
    if old == label:
        return False, row
    if label is None:
        assert row is not None
        session.delete(row)
        row = None
    elif row is None:
        row = ImageLabel(image_id=image_id, label=label, set_by=user.id, set_at=utcnow())
        session.add(row)
    else:
        row.label, row.set_by, row.set_at = label, user.id, utcnow()
    session.add(
        LabelEvent(
            project_id=project.id,
            image_id=image_id,
            old_label=old,
            new_label=label,
            source=LabelSource.human.value,
            user_id=user.id,
        )
    )
    session.flush()
    return True, row


def set_image_label(
    session: Session, project: Project, image: Image, value: LabelValue | None, user: User
) -> ImageLabelRead:
    label = resolve_label(project, value) if value is not None else None
    _, row = _set_image_label(session, project, image.id, label, user)
    return _label_read(project, image.id, row)


def bulk_image_labels(
    session: Session,
    project: Project,
    items: Sequence[BulkImageLabelItem],
    user: User,
    *,
    only_unlabelled: bool = False,
) -> BulkImageLabelsResult:
    ids = [item.image_id for item in items]
    if len(set(ids)) != len(ids):
        raise HTTPException(422, "an image_id appears more than once")
    found = set(
        session.scalars(select(Image.id).where(Image.project_id == project.id, Image.id.in_(ids)))
    )
    missing = [i for i in ids if i not in found]
    if missing:
        shown = ", ".join(str(i) for i in missing[:20])
        raise HTTPException(404, f"images not found in this project: {shown}")
    labels = [resolve_label(project, i.label) if i.label is not None else None for i in items]
    labelled: set[int] = set()
    if only_unlabelled:
        labelled = set(
            session.scalars(select(ImageLabel.image_id).where(ImageLabel.image_id.in_(ids)))
        )
    updated_ids = []
    out = []
    for item, label in zip(items, labels, strict=True):
        if item.image_id in labelled:
            row = session.scalar(select(ImageLabel).where(ImageLabel.image_id == item.image_id))
            out.append(_label_read(project, item.image_id, row))
            continue
        changed, row = _set_image_label(session, project, item.image_id, label, user)
        if changed:
            updated_ids.append(item.image_id)
        out.append(_label_read(project, item.image_id, row))
    return BulkImageLabelsResult(
        updated=len(updated_ids),
        unchanged=len(items) - len(updated_ids),
        updated_ids=updated_ids,
        labels=out,
    )


def cells_state(session: Session, project: Project, image_id: int) -> CellsState:
    version = session.scalar(select(Image.labels_version).where(Image.id == image_id))
    cells = session.scalars(
        select(PatchLabel)
        .where(PatchLabel.image_id == image_id)
        .order_by(PatchLabel.row, PatchLabel.col)
    ).all()
    # Who made the current version: the review screen tells "you, in another tab" from
    # "another reviewer" when its save meets a newer version.
    saved_by = session.scalar(
        select(LabelEvent.user_id)
        .where(LabelEvent.image_id == image_id, LabelEvent.labels_version == version)
        .order_by(LabelEvent.id.desc())
        .limit(1)
    )
    return CellsState(
        image_id=image_id,
        version=version or 0,
        saved_by=saved_by,
        rows=project.grid_rows,
        cols=project.grid_cols,
        cells=[CellRead.model_validate(c) for c in cells],
    )


def check_model_versions(session: Session, project: Project, ids: set[int | None]) -> None:
    """404 unless every id names a model version of this project (a cell taken from a
    prediction names the model that made it; another project's, or none, is refused)."""
    wanted = {i for i in ids if i is not None}
    if not wanted:
        return
    found = set(
        session.scalars(
            select(ModelVersion.id).where(
                ModelVersion.id.in_(wanted), ModelVersion.project_id == project.id
            )
        )
    )
    missing = sorted(wanted - found)
    if missing:
        raise ProblemError(
            404,
            f"model version {missing[0]} not found in project {project.id} (deleted, or "
            "another project's): reload the image to take cells from its current map, or "
            "leave model_version_id out",
        )


def write_cells(
    session: Session, project: Project, image: Image, body: CellsWrite, user: User
) -> CellsState:
    """Apply cell labels if ``base_version`` is current; else 409 with the current state.

    The version check and bump is one conditional UPDATE, so of two concurrent writers
    based on the same version exactly one wins, on SQLite and PostgreSQL alike.
    """
    seen: set[tuple[int, int]] = set()
    resolved: list[tuple[int, int, int | None]] = []
    for cell in body.cells:
        if cell.row >= project.grid_rows or cell.col >= project.grid_cols:
            raise HTTPException(
                422,
                f"cell ({cell.row}, {cell.col}) is outside the "
                f"{project.grid_rows}x{project.grid_cols} grid",
            )
        if (cell.row, cell.col) in seen:
            raise HTTPException(422, f"cell ({cell.row}, {cell.col}) appears more than once")
        seen.add((cell.row, cell.col))
        label = resolve_cell_label(project, cell.label) if cell.label is not None else None
        resolved.append((cell.row, cell.col, label))
    check_model_versions(session, project, {c.model_version_id for c in body.cells})
    image_id = image.id
    result = session.execute(
        update(Image)
        .where(Image.id == image_id, Image.labels_version == body.base_version)
        .values(labels_version=Image.labels_version + 1)
        .execution_options(synchronize_session=False)
    )
    if result.rowcount != 1:  # type: ignore[attr-defined]
        session.rollback()
        current = cells_state(session, project, image_id)
        raise ProblemError(
            409,
            f"the cells changed since version {body.base_version} (now version "
            f"{current.version}); reload, reapply your edits and send the new version",
            current=current.model_dump(mode="json"),
        )
    version = body.base_version + 1
    existing = {
        (c.row, c.col): c
        for c in session.scalars(select(PatchLabel).where(PatchLabel.image_id == image_id))
    }
    now = utcnow()
    for (row, col, label), cell in zip(resolved, body.cells, strict=True):
        current_row = existing.get((row, col))
        old = current_row.label if current_row is not None else None
        if label is None:
            if current_row is None:
                continue
            session.delete(current_row)
        elif current_row is None:
            session.add(
                PatchLabel(
                    image_id=image_id,
                    row=row,
                    col=col,
                    label=label,
                    reviewed_by=user.id,
                    reviewed_at=now,
                    source=cell.source,
                    model_version_id=cell.model_version_id,
                    from_prediction=cell.from_prediction,
                )
            )
        else:
            if old == label and current_row.source == cell.source:
                continue
            current_row.label = label
            current_row.reviewed_by, current_row.reviewed_at = user.id, now
            current_row.source = cell.source
            current_row.model_version_id = cell.model_version_id
            current_row.from_prediction = cell.from_prediction
            current_row.point_import_id = None  # a reviewer's label now, not the import's
        session.add(
            LabelEvent(
                project_id=project.id,
                image_id=image_id,
                row=row,
                col=col,
                old_label=old,
                new_label=label,
                source=cell.source,
                model_version_id=cell.model_version_id,
                user_id=user.id,
                created_at=now,
                labels_version=version,
            )
        )
    session.commit()
    return cells_state(session, project, image_id)


@dataclass
class ImportedCells:
    """What ``import_cells`` did: cells written, already equal, kept (reviewed before)."""

    stored: int = 0
    unchanged: int = 0
    kept: int = 0
    images: list[int] = field(default_factory=list)


# Images whose cells are read and written per statement.
IMPORT_BATCH = 500


def import_cells(
    session: Session,
    project: Project,
    cells: Mapping[int, Mapping[tuple[int, int], int]],
    user: User,
    *,
    point_import_id: int,
    replace_reviewed: bool = False,
) -> ImportedCells:
    """Write imported human labels for many images in the session's transaction (the
    caller commits once, so an import is stored whole or not at all). Cells already
    reviewed are kept unless ``replace_reviewed``; each changed image's labels version
    goes up by one, so a reviewer's stale save meets a 409 as after any write."""
    result = ImportedCells()
    now = utcnow()
    image_ids = sorted(cells)
    for start in range(0, len(image_ids), IMPORT_BATCH):
        batch = image_ids[start : start + IMPORT_BATCH]
        existing = {
            (c.image_id, c.row, c.col): c
            for c in session.scalars(select(PatchLabel).where(PatchLabel.image_id.in_(batch)))
        }
        versions: dict[int, int] = {
            image_id: version
            for image_id, version in session.execute(
                select(Image.id, Image.labels_version).where(Image.id.in_(batch))
            )
        }
        new_rows: list[dict[str, object]] = []
        events: list[dict[str, object]] = []
        changed: list[int] = []
        for image_id in batch:
            version = (versions.get(image_id) or 0) + 1
            touched = False
            for (row, col), label in sorted(cells[image_id].items()):
                current = existing.get((image_id, row, col))
                if current is not None and current.label == label:
                    result.unchanged += 1
                    continue
                if current is not None and not replace_reviewed:
                    result.kept += 1
                    continue
                touched = True
                result.stored += 1
                events.append(
                    {
                        "project_id": project.id,
                        "image_id": image_id,
                        "row": row,
                        "col": col,
                        "old_label": current.label if current is not None else None,
                        "new_label": label,
                        "source": LabelSource.human.value,
                        "user_id": user.id,
                        "created_at": now,
                        "labels_version": version,
                    }
                )
                if current is None:
                    new_rows.append(
                        {
                            "image_id": image_id,
                            "row": row,
                            "col": col,
                            "label": label,
                            "reviewed_by": user.id,
                            "reviewed_at": now,
                            "source": LabelSource.human.value,
                            "from_prediction": False,
                            "point_import_id": point_import_id,
                        }
                    )
                else:
                    current.label, current.reviewed_by, current.reviewed_at = label, user.id, now
                    current.source, current.model_version_id = LabelSource.human.value, None
                    current.from_prediction, current.point_import_id = False, point_import_id
            if touched:
                changed.append(image_id)
        if new_rows:
            session.execute(insert(PatchLabel), new_rows)
        if events:
            session.execute(insert(LabelEvent), events)
        if changed:
            session.execute(
                update(Image)
                .where(Image.id.in_(changed))
                .values(labels_version=Image.labels_version + 1)
                .execution_options(synchronize_session=False)
            )
        session.flush()
        result.images.extend(changed)
    return result


def history(session: Session, image_id: int, *, limit: int, before: int | None) -> list[LabelEvent]:
    query = select(LabelEvent).where(LabelEvent.image_id == image_id)
    if before is not None:
        query = query.where(LabelEvent.id < before)
    return list(session.scalars(query.order_by(LabelEvent.id.desc()).limit(limit)))
