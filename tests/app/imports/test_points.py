"""Reading point files and placing points in grid cells, without a database."""

from __future__ import annotations

import pytest

from app.imports.point_votes import vote_cells
from app.imports.points import (
    ImageInfo,
    LocatedPoint,
    PointFileError,
    cell_of,
    image_index,
    locate_points,
    parse_points,
)
from ml.grid import grid_cells


@pytest.mark.parametrize(
    ("width", "height", "rows", "cols"),
    [(96, 64, 2, 3), (904, 470, 5, 8), (7, 5, 5, 7), (101, 33, 4, 6)],
)
def test_cell_of_agrees_with_the_grid_for_every_pixel(
    width: int, height: int, rows: int, cols: int
) -> None:
    for cell in grid_cells(width, height, rows, cols):
        for x in (cell.x, cell.x + cell.w - 1, cell.x + cell.w - 0.01):
            assert cell_of(x, width, cols) == cell.col
        for y in (cell.y, cell.y + cell.h - 1, cell.y + cell.h - 0.01):
            assert cell_of(y, height, rows) == cell.row
    assert cell_of(width, width, cols) == cols - 1  # a fraction of exactly 1.0


def test_formats_are_told_apart_by_their_header() -> None:
    coralnet = parse_points(b"Name,Row,Column,Label,Aux1\na.jpg,10,20,Sand,x\n")
    assert coralnet.format == "coralnet" and coralnet.coordinates == "pixel"
    point = coralnet.points[0]
    assert (point.image, point.x, point.y, point.code) == ("a.jpg", 20.0, 10.0, "Sand")
    assert coralnet.ignored_columns == ["Aux1"]
    plain = parse_points(b"filename\tx\ty\tcode\nsite/a.jpg\t0.5\t0.25\tFerny\n")
    assert plain.format == "points" and plain.delimiter == "\t"
    assert plain.coordinates == "fraction"
    assert parse_points(b"image,x,y,label\na.jpg,0.5,0.5,F\n", "pixel").coordinates == "pixel"
    assert parse_points(b"image,x,y,label\na.jpg,5,0.5,F\n").coordinates == "pixel"
    # Windows line ends, blank lines and back-slashed folders.
    crlf = parse_points(b"image,x,y,label\r\n\r\nsite\\a.jpg,1,2,F\r\n\r\n")
    assert crlf.rows == 1 and crlf.points[0].image == "site/a.jpg"


def test_whole_file_errors() -> None:
    with pytest.raises(PointFileError, match="not UTF-8"):
        parse_points("image,x,y,label\né.jpg,1,1,F\n".encode("cp1252"))
    with pytest.raises(PointFileError, match="no point columns"):
        parse_points(b"image,x,label\na.jpg,1,F\n")
    with pytest.raises(PointFileError, match="empty"):
        parse_points(b"\n\n")


def _images() -> dict[str, list[ImageInfo]]:
    return image_index(
        [
            ImageInfo(1, "a.jpg", "site-1", 96, 64),
            ImageInfo(2, "a.jpg", "site-2", 96, 64),
            ImageInfo(3, "b.jpg", None, 96, 64),
        ]
    )


def test_same_named_images_need_their_folder() -> None:
    parsed = parse_points(
        b"image,x,y,label\na.jpg,1,1,F\nsite-2/a.jpg,1,1,F\nother/b.jpg,95,63,F\nB.JPG,1,1,F\n",
        "pixel",
    )
    located, problems = locate_points(parsed, _images(), 2, 3)
    assert [(p.image_id, p.row, p.col) for p in located] == [(2, 0, 0), (3, 1, 2)]
    messages = {p.line: p.problem for p in problems}
    assert "2 images in this project are named 'a.jpg'" in messages[2]
    assert "folders: site-1, site-2" in messages[2]
    assert "no image named 'B.JPG'" in messages[5]


def test_votes_take_the_majority_and_report_ties() -> None:
    points = [
        LocatedPoint(2, 1, 0, 0, "A"),
        LocatedPoint(3, 1, 0, 0, "A"),
        LocatedPoint(4, 1, 0, 0, "B"),
        LocatedPoint(5, 1, 0, 1, "A"),
        LocatedPoint(6, 1, 0, 1, "B"),
        LocatedPoint(7, 1, 1, 1, "S"),
        LocatedPoint(8, 1, 1, 1, "B"),  # with S skipped, B is alone: no conflict
        LocatedPoint(9, 1, 1, 2, "?"),
    ]
    result = vote_cells(points, {"A": 1, "B": 2, "S": None})
    assert result.cells == {1: {(0, 0): 1, (1, 1): 2}}
    assert [(n.row, n.col, n.votes, n.label) for n in result.conflicts] == [(0, 0, {1: 2, 2: 1}, 1)]
    assert [(n.row, n.col, n.label, n.lines) for n in result.ties] == [(0, 1, None, [5, 6])]
    assert result.skipped_points == 1 and result.voting_points == 6
    assert [p.line for p in result.problems] == [9]
