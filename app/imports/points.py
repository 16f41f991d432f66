"""Read point annotations into checked points: CoralNet's annotation export or a plain
points CSV, pure functions over bytes and plain records (no database).

Two layouts are recognised by their header:

* CoralNet (``Name``, ``Row``, ``Column``, ``Label``; any other column CoralNet writes,
  such as ``Date`` or ``Aux1``, is ignored): Row and Column are the point's pixel
  position (y, x) in the full-size image, 0-based, as CoralNet's export writes them.
* points (``image``, ``x``, ``y``, ``label``): pixel coordinates, or fractions of the
  image's width and height (0..1); ``auto`` reads the file as fractions when every
  coordinate in it lies in 0..1.

A whole file is refused (``PointFileError``) only when it cannot be read as such a
table: not UTF-8/UTF-16 text, no recognisable header, too large. Everything wrong
with one row is that row's problem, reported with its line number, and the row is
left out.
"""

from __future__ import annotations

import csv
import io
import math
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Literal

from ml.errors import SeagrassError

# 100k points is a large CoralNet source; twice that and 32 MB bound one request.
MAX_POINT_FILE_BYTES = 32 * 1024 * 1024
MAX_POINT_ROWS = 200_000
MAX_CODE_LENGTH = 100
MAX_NAME_LENGTH = 255
# Problems listed one by one in a report; the rest are counted by kind.
MAX_REPORTED_PROBLEMS = 500
DELIMITERS = (",", ";", "\t")

PointFormat = Literal["coralnet", "points"]
Coordinates = Literal["auto", "pixel", "fraction"]

# Header names (case and surrounding space ignored) -> the field they fill.
_COLUMNS: dict[PointFormat, dict[str, str]] = {
    "coralnet": {
        "name": "image",
        "row": "y",
        "column": "x",
        "label": "code",
        "label code": "code",
    },
    "points": {
        "image": "image",
        "filename": "image",
        "file": "image",
        "x": "x",
        "y": "y",
        "label": "code",
        "code": "code",
    },
}
_REQUIRED = ("image", "x", "y", "code")


class PointFileError(SeagrassError):
    """The file as a whole cannot be read as point annotations (nothing is stored)."""


@dataclass(frozen=True)
class RowProblem:
    line: int
    problem: str
    image: str | None = None


@dataclass(frozen=True)
class ParsedPoint:
    line: int
    image: str
    x: float
    y: float
    code: str


@dataclass
class ParsedFile:
    format: PointFormat
    delimiter: str
    rows: int
    points: list[ParsedPoint]
    problems: list[RowProblem]
    coordinates: Literal["pixel", "fraction"]
    ignored_columns: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class ImageInfo:
    """What locating a point needs of an image in the project."""

    id: int
    filename: str
    folder: str | None
    width: int
    height: int


@dataclass(frozen=True)
class LocatedPoint:
    line: int
    image_id: int
    row: int
    col: int
    code: str


def decode_text(data: bytes) -> str:
    """UTF-8 (with or without a byte-order mark) or UTF-16 with one; else a clear error."""
    if data.startswith((b"\xff\xfe", b"\xfe\xff")):
        try:
            return data.decode("utf-16")
        except UnicodeDecodeError as exc:
            raise PointFileError(
                f"the file starts as UTF-16 text but is not: {exc.reason}"
            ) from None
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data[: exc.start].count(b"\n") + 1
        raise PointFileError(
            f"the file is not UTF-8 text (line {line} has byte 0x{data[exc.start]:02x}); "
            "save it as 'CSV UTF-8' and import it again"
        ) from None


def _header_fields(header: Sequence[str], fmt: PointFormat) -> dict[int, str]:
    names = _COLUMNS[fmt]
    found: dict[int, str] = {}
    for index, name in enumerate(header):
        target = names.get(name.strip().lower())
        if target is not None and target not in found.values():
            found[index] = target
    return found


def _detect(first_line: str) -> tuple[str, PointFormat, list[str]]:
    """Delimiter, layout and header of the file, from its first line."""
    for delimiter in DELIMITERS:
        header = next(csv.reader([first_line], delimiter=delimiter), [])
        for fmt in ("coralnet", "points"):
            if set(_header_fields(header, fmt).values()) >= set(_REQUIRED):
                return delimiter, fmt, header
    shown = first_line[:120]
    raise PointFileError(
        "no point columns found: the first line must name Name, Row, Column and Label "
        "(CoralNet's export) or image, x, y and label (a points CSV), separated by commas, "
        f"semicolons or tabs; it reads {shown!r}"
    )


def _number(text: str) -> float | None:
    try:
        value = float(text.strip().replace(",", ".") if text.count(",") == 1 else text)
    except ValueError:
        return None
    return value if math.isfinite(value) else None


def parse_points(data: bytes, coordinates: Coordinates = "auto") -> ParsedFile:
    """Every row of the file as a point or a problem; PointFileError for the whole."""
    if len(data) > MAX_POINT_FILE_BYTES:
        raise PointFileError(
            f"the file is larger than {MAX_POINT_FILE_BYTES // (1024 * 1024)} MB; "
            "split it into smaller files"
        )
    text = decode_text(data)
    if not text.strip():
        raise PointFileError("the file is empty")
    first_line = text.splitlines()[0]
    delimiter, fmt, header = _detect(first_line)
    fields = _header_fields(header, fmt)
    ignored = [name.strip() for i, name in enumerate(header) if i not in fields and name.strip()]
    reader = csv.reader(io.StringIO(text, newline=""), delimiter=delimiter, strict=True)
    points: list[ParsedPoint] = []
    problems: list[RowProblem] = []
    rows = 0
    try:
        next(reader)
        for record in reader:
            if not any(value.strip() for value in record):
                continue  # blank lines (a trailing one, Excel's padding)
            rows += 1
            if rows > MAX_POINT_ROWS:
                raise PointFileError(
                    f"the file has more than {MAX_POINT_ROWS:,} rows; split it into smaller files"
                )
            point = _parse_row(reader.line_num, record, fields)
            if isinstance(point, ParsedPoint):
                points.append(point)
            else:
                problems.append(point)
    except csv.Error as exc:
        raise PointFileError(f"line {reader.line_num} is not valid CSV: {exc}") from None
    if fmt == "coralnet":
        chosen: Literal["pixel", "fraction"] = "pixel"
    elif coordinates == "auto":
        fractions = bool(points) and all(0 <= p.x <= 1 and 0 <= p.y <= 1 for p in points)
        chosen = "fraction" if fractions else "pixel"
    else:
        chosen = coordinates
    return ParsedFile(fmt, delimiter, rows, points, problems, chosen, ignored)


def _parse_row(line: int, record: list[str], fields: dict[int, str]) -> ParsedPoint | RowProblem:
    values = {target: record[i].strip() if i < len(record) else "" for i, target in fields.items()}
    image = values["image"].replace("\\", "/")
    if not image:
        return RowProblem(line, "no image name")
    if len(image) > MAX_NAME_LENGTH:
        return RowProblem(line, f"image name longer than {MAX_NAME_LENGTH} characters")
    x, y = _number(values["x"]), _number(values["y"])
    if x is None or y is None:
        shown = values["x"] if x is None else values["y"]
        return RowProblem(line, f"coordinate {shown[:40]!r} is not a number", image)
    code = values["code"]
    if not code:
        return RowProblem(line, "no label", image)
    if len(code) > MAX_CODE_LENGTH:
        return RowProblem(line, f"label longer than {MAX_CODE_LENGTH} characters", image)
    return ParsedPoint(line, image, x, y, code)


def image_index(images: Iterable[ImageInfo]) -> dict[str, list[ImageInfo]]:
    """The project's images by every name a row may use: ``name`` and ``folder/name``."""
    index: dict[str, list[ImageInfo]] = {}
    for image in images:
        index.setdefault(image.filename, []).append(image)
        if image.folder:
            index.setdefault(f"{image.folder}/{image.filename}", []).append(image)
    return index


def _find(index: dict[str, list[ImageInfo]], name: str) -> ImageInfo | str:
    matches = index.get(name) or index.get(name.rsplit("/", 1)[-1]) or []
    if len(matches) == 1:
        return matches[0]
    if not matches:
        return f"no image named {name!r} in this project"
    folders = ", ".join(sorted({m.folder or "(no folder)" for m in matches})[:5])
    return (
        f"{len(matches)} images in this project are named {name!r} (folders: {folders}); "
        "write the name as folder/name"
    )


def cell_of(position: float, length: int, parts: int) -> int:
    """The grid index along one axis of pixel ``position`` (in 0..length), the cells
    split as ``ml.grid.split_bounds`` splits them (the first length % parts one larger)."""
    base, extra = divmod(length, parts)
    pixel = min(int(position), length - 1)
    wide = extra * (base + 1)
    return pixel // (base + 1) if pixel < wide else extra + (pixel - wide) // base


def locate_points(
    parsed: ParsedFile, images: dict[str, list[ImageInfo]], rows: int, cols: int
) -> tuple[list[LocatedPoint], list[RowProblem]]:
    """The grid cell of every point; unknown images, points outside their image and
    repeated points are problems of their row."""
    located: list[LocatedPoint] = []
    problems: list[RowProblem] = []
    seen: dict[tuple[int, float, float], ParsedPoint] = {}
    fraction = parsed.coordinates == "fraction"
    for point in parsed.points:
        found = _find(images, point.image)
        if isinstance(found, str):
            problems.append(RowProblem(point.line, found, point.image))
            continue
        x, y = (point.x * found.width, point.y * found.height) if fraction else (point.x, point.y)
        limit = 1.0 if fraction else None
        inside = (
            0 <= point.x <= limit and 0 <= point.y <= limit
            if limit is not None
            else 0 <= x < found.width and 0 <= y < found.height
        )
        if not inside:
            what = "fractions 0..1" if fraction else f"0..{found.width - 1} x 0..{found.height - 1}"
            problems.append(
                RowProblem(
                    point.line,
                    f"point ({point.x:g}, {point.y:g}) is outside the image ({what})",
                    point.image,
                )
            )
            continue
        key = (found.id, x, y)
        first = seen.get(key)
        if first is not None:
            problems.append(RowProblem(point.line, _repeat(point, first), point.image))
            continue
        seen[key] = point
        located.append(
            LocatedPoint(
                point.line,
                found.id,
                cell_of(y, found.height, rows),
                cell_of(x, found.width, cols),
                point.code,
            )
        )
    return located, problems


def _repeat(point: ParsedPoint, first: ParsedPoint) -> str:
    if point.code == first.code:
        return f"duplicate of line {first.line}; left out"
    return (
        f"same point as line {first.line}, which says {first.code!r}; "
        f"this row's {point.code!r} is left out"
    )


def code_counts(points: Iterable[LocatedPoint]) -> Counter[str]:
    return Counter(point.code for point in points)


def problem_summary(problems: Sequence[RowProblem]) -> dict[str, int]:
    """How many rows have each kind of problem (the message up to its first detail)."""
    kinds: Counter[str] = Counter()
    for problem in problems:
        kinds[_kind(problem.problem)] += 1
    return dict(kinds.most_common())


def _kind(message: str) -> str:
    for marker, kind in (
        ("no image named", "unknown image"),
        ("images in this project are named", "ambiguous image name"),
        ("outside the image", "point outside the image"),
        ("duplicate of line", "duplicate row"),
        ("same point as line", "same point, another label"),
        ("is not a number", "coordinate not a number"),
        ("unknown label code", "unknown label code"),
    ):
        if marker in message:
            return kind
    return message
