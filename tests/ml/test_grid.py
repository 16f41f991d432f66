import numpy as np
import pytest

from ml.errors import GridError
from ml.grid import grid_cells, split_bounds


@pytest.mark.parametrize(("length", "parts"), [(470, 5), (904, 8), (4624, 8), (7, 3), (5, 5)])
def test_split_bounds_match_numpy_array_split(length: int, parts: int) -> None:
    expected = [(int(c[0]), int(c[-1]) + 1) for c in np.array_split(np.arange(length), parts)]
    assert split_bounds(length, parts) == expected


def test_cells_cover_the_image_exactly_once_in_row_major_order() -> None:
    cells = grid_cells(904, 470, rows=5, cols=8)
    assert len(cells) == 40
    assert [(c.row, c.col) for c in cells] == [(r, c) for r in range(5) for c in range(8)]
    covered = np.zeros((470, 904), dtype=int)
    for cell in cells:
        covered[cell.y : cell.y + cell.h, cell.x : cell.x + cell.w] += 1
    assert (covered == 1).all()


def test_deepseagrass_grid_has_the_papers_patch_size() -> None:
    cells = grid_cells(4624, 2600, rows=5, cols=8)
    assert {(c.w, c.h) for c in cells} == {(578, 520)}


@pytest.mark.parametrize(("rows", "cols"), [(0, 8), (5, 0), (-1, 3)])
def test_empty_grids_are_refused(rows: int, cols: int) -> None:
    with pytest.raises(GridError, match="at least 1"):
        grid_cells(100, 100, rows, cols)


def test_image_smaller_than_grid_is_refused() -> None:
    with pytest.raises(GridError, match="smaller than"):
        grid_cells(6, 4, rows=5, cols=8)
