"""Bodies of the point-import endpoints: the preview (what the file holds, the mapping
to confirm) and the result of an import (what was stored, what was not and why)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field


class PointProblemRead(BaseModel):
    line: int = Field(description="Line of the file (1 is the header)")
    problem: str
    image: str | None = None


class CodeRead(BaseModel):
    """One label code of the file: how many points carry it and where it maps."""

    code: str
    points: int
    # Class index, -1 for Unclassified, null for skip.
    label: int | None
    label_name: str = Field(description="The class name, 'Unclassified' or 'skip'")
    remembered: bool = Field(description="The mapping comes from an earlier import")


class CellNoteRead(BaseModel):
    """A cell whose points disagree (a conflict, stored by majority) or tie (not stored)."""

    image_id: int
    image: str
    row: int
    col: int
    votes: dict[str, int]
    lines: list[int]
    label: str | None


class PointFileRead(BaseModel):
    """What the file holds, matched against the project (nothing stored)."""

    filename: str
    format: Literal["coralnet", "points"]
    delimiter: str
    coordinates: Literal["pixel", "fraction"]
    rows: int = Field(description="Data rows read (blank lines not counted)")
    points: int = Field(description="Rows located in a cell of an image of the project")
    images: int = Field(description="Images of the project the points fall on")
    codes: list[CodeRead]
    classes: list[str]
    unclassified_allowed: bool
    ignored_columns: list[str]
    problems: list[PointProblemRead] = Field(description="Rows left out, the first 500")
    problems_total: int
    problem_kinds: dict[str, int]


class PointImportResult(PointFileRead):
    import_id: int
    cells_stored: int
    cells_unchanged: int = Field(description="Cells that already had the imported label")
    cells_kept: int = Field(description="Reviewed cells left as they were")
    images_changed: int
    points_used: int
    points_skipped: int = Field(description="Points whose code maps to skip")
    conflicts: list[CellNoteRead]
    ties: list[CellNoteRead]
    conflicts_total: int
    ties_total: int
    trainings_started: dict[str, int] = Field(default_factory=dict)
