"""Turn located points into cell labels: each point votes for its grid cell's label
through the code mapping, and a cell takes the majority of its votes.

A mapping sends each code to a class index, to Unclassified (-1) or to None (skip:
the point does not vote). A cell whose votes disagree is reported as a conflict when
one label still has most votes (that label is stored) and as a tie when two or more
share the most (nothing is stored for it).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

from app.imports.points import LocatedPoint, RowProblem

CellKey = tuple[int, int, int]  # image id, row, col


@dataclass(frozen=True)
class CellNote:
    """A cell whose points disagree: the votes per label, the lines that cast them."""

    image_id: int
    row: int
    col: int
    votes: dict[int, int]
    lines: list[int]
    # The stored label (a conflict's majority); None for a tie, where nothing is stored.
    label: int | None


@dataclass
class VoteResult:
    # image id -> {(row, col): label}
    cells: dict[int, dict[tuple[int, int], int]] = field(default_factory=dict)
    conflicts: list[CellNote] = field(default_factory=list)
    ties: list[CellNote] = field(default_factory=list)
    skipped_points: int = 0
    voting_points: int = 0
    problems: list[RowProblem] = field(default_factory=list)

    @property
    def cell_count(self) -> int:
        return sum(len(cells) for cells in self.cells.values())


def vote_cells(points: Iterable[LocatedPoint], mapping: Mapping[str, int | None]) -> VoteResult:
    result = VoteResult()
    ballots: dict[CellKey, list[tuple[int, int]]] = {}  # cell -> [(label, line)]
    for point in points:
        if point.code not in mapping:
            result.problems.append(
                RowProblem(
                    point.line,
                    f"unknown label code {point.code!r}: map it to a class, Unclassified or skip",
                )
            )
            continue
        label = mapping[point.code]
        if label is None:
            result.skipped_points += 1
            continue
        result.voting_points += 1
        ballots.setdefault((point.image_id, point.row, point.col), []).append((label, point.line))
    for (image_id, row, col), votes in sorted(ballots.items()):
        tally = Counter(label for label, _ in votes)
        ranked = tally.most_common()
        top = ranked[0][1]
        leaders = [label for label, count in ranked if count == top]
        chosen = leaders[0] if len(leaders) == 1 else None
        if len(tally) > 1:
            note = CellNote(
                image_id, row, col, dict(ranked), sorted(line for _, line in votes), chosen
            )
            (result.conflicts if chosen is not None else result.ties).append(note)
        if chosen is not None:
            result.cells.setdefault(image_id, {})[(row, col)] = chosen
    return result
