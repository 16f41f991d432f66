"""Photos no model can map, and why: one rule for uploads, predict jobs, grid changes,
progress counts and exports.

A photo is too small when the project's grid would leave a cell without a pixel (the
rule of ``ml.grid.validate_grid``); it is unreadable when a predict job finds that its
stored file does not decode. Either way the photo keeps its row and its file (it can be
tagged, seen and deleted), but predict jobs and "predicted X of Y" leave it out, and
the reason says what happened and what to do.
"""

from __future__ import annotations

from typing import Any, Literal

from sqlalchemy import or_, select, update
from sqlalchemy.orm import Session

from app.images.models import Image
from ml.errors import GridError
from ml.grid import validate_grid

UnmappableKind = Literal["too_small", "unreadable"]
TOO_SMALL: UnmappableKind = "too_small"
UNREADABLE: UnmappableKind = "unreadable"
REASON_LENGTH = 300
# The decoder's words kept in an unreadable photo's reason (the rest is ours).
DETAIL_LENGTH = 180

# The images a model can map (an SQL condition for queries over Image).
MAPPABLE: Any = Image.unmappable.is_(None)


def too_small_reason(width: int, height: int, rows: int, cols: int) -> str | None:
    """Why a width x height photo cannot be mapped on a rows x cols grid, or None."""
    try:
        validate_grid(rows, cols, width, height)
    except GridError:
        return (
            f"Too small to map: {width}x{height} px, but the grid of {rows} rows x {cols} "
            f"columns needs at least {cols}x{rows} px (a pixel per cell). "
            "Upload the full-size photo."
        )
    return None


def unreadable_reason(error: str) -> str:
    """Why a stored photo whose file does not decode cannot be mapped."""
    detail = error.strip().rstrip(".") or "no detail"
    if len(detail) > DETAIL_LENGTH:
        detail = detail[: DETAIL_LENGTH - 1] + "…"
    return (
        "Cannot be read: the stored file does not open as a photo "
        f"({detail}). Delete it and upload an intact copy."
    )


def mark(image: Image, kind: UnmappableKind, reason: str) -> None:
    image.unmappable = kind
    image.unmappable_reason = reason[:REASON_LENGTH]


def mark_too_small(image: Image, rows: int, cols: int) -> None:
    """Mark ``image`` too small when it is, for a rows x cols grid."""
    reason = too_small_reason(image.width, image.height, rows, cols)
    if reason is not None:
        mark(image, TOO_SMALL, reason)


def regrid(session: Session, project_id: int, rows: int, cols: int) -> None:
    """After the project's grid changed: the photos too small for the old grid are
    tried again, those too small for the new one are marked (an unreadable file stays
    unreadable)."""
    session.execute(
        update(Image)
        .where(Image.project_id == project_id, Image.unmappable == TOO_SMALL)
        .values(unmappable=None, unmappable_reason=None)
        .execution_options(synchronize_session="fetch")
    )
    small = session.scalars(
        select(Image).where(
            Image.project_id == project_id, or_(Image.width < cols, Image.height < rows)
        )
    )
    for image in small:
        mark_too_small(image, rows, cols)
