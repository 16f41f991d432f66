"""Split an image into a rows x cols grid of patches that covers it completely.

Sizes rarely divide evenly (2600 / 5 does, 4624 / 8 does, 470 / 5 does not), so the
index ranges are split as numpy's ``array_split`` does: the first ``n % parts`` chunks
are one pixel larger. Every cell keeps its pixel box so the UI can draw it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from ml.errors import GridError

# The most rows (and columns) a project's grid and a prediction request may have: the
# service's forms, its project schemas and its /predict setting all read this one.
MAX_GRID = 64


@dataclass(frozen=True, slots=True)
class Cell:
    """One grid cell: its position in the grid and its pixel box in the image."""

    row: int
    col: int
    x: int
    y: int
    w: int
    h: int

    def box(self) -> tuple[int, int, int, int]:
        """The box as PIL's (left, upper, right, lower)."""
        return (self.x, self.y, self.x + self.w, self.y + self.h)

    def to_dict(self) -> dict[str, int]:
        return asdict(self)


def split_bounds(length: int, parts: int) -> list[tuple[int, int]]:
    """(start, stop) of each of ``parts`` near-equal chunks of ``range(length)``."""
    if parts <= 0:
        raise GridError(f"cannot split into {parts} parts: rows and cols must be at least 1")
    base, extra = divmod(length, parts)
    bounds = []
    start = 0
    for index in range(parts):
        stop = start + base + (1 if index < extra else 0)
        bounds.append((start, stop))
        start = stop
    return bounds


def validate_grid(
    rows: int, cols: int, width: int | None = None, height: int | None = None
) -> None:
    """Raise GridError unless a rows x cols grid fits an image of the given size."""
    if not isinstance(rows, int) or not isinstance(cols, int) or rows < 1 or cols < 1:
        raise GridError(f"grid must have at least 1 row and 1 column, got {rows} x {cols}")
    if width is not None and height is not None and (width < cols or height < rows):
        raise GridError(
            f"image of {width}x{height} px is smaller than the {rows} x {cols} grid "
            "(every cell needs at least one pixel)"
        )


def grid_cells(width: int, height: int, rows: int, cols: int) -> list[Cell]:
    """The cells of a rows x cols grid over a width x height image, row-major."""
    validate_grid(rows, cols, width, height)
    row_bounds = split_bounds(height, rows)
    col_bounds = split_bounds(width, cols)
    return [
        Cell(row=r, col=c, x=x0, y=y0, w=x1 - x0, h=y1 - y0)
        for r, (y0, y1) in enumerate(row_bounds)
        for c, (x0, x1) in enumerate(col_bounds)
    ]
