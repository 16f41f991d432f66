"""Cover-class scales: the percent edges a project bins its cover figures by, the
well-known scales offered as presets, and the rules a scale of a project's own keeps
(checked here once; the web UI reads the same limits from ``/ui-config``)."""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

from ml.cover_stats import DEFAULT_COVER_CLASSES, class_name
from ml.errors import SeagrassError

# A scale spans all of percent cover, in this many classes.
LOWEST_EDGE = 0.0
HIGHEST_EDGE = 100.0
MIN_BINS = 2
MAX_BINS = 10
EXAMPLE = "0, 10, 30, 70, 100"


@dataclass(frozen=True)
class Scale:
    key: str
    name: str
    bounds: tuple[float, ...]
    note: str


# Braun-Blanquet's cover classes 2-5 are 5-25, 25-50, 50-75 and 75-100 %; a cover figure
# cannot tell r, + and 1 (few individuals, under 5 %) apart, so they are one 0-5 class.
# Domin's 4-10 are 4-10, 10-25, 25-33, 33-50, 50-75, 75-90 and 90-100 %, 3 is 1-4 %; +, 1
# and 2 (under 1 %) are one 0-1 class.
SCALES: tuple[Scale, ...] = (
    Scale(
        "default",
        "Braun-Blanquet",
        DEFAULT_COVER_CLASSES,
        "classes r, + and 1 (under 5 %) are one 0-5 class",
    ),
    Scale(
        "domin",
        "Domin",
        (0.0, 1.0, 4.0, 10.0, 25.0, 33.0, 50.0, 75.0, 90.0, 100.0),
        "classes +, 1 and 2 (under 1 %) are one 0-1 class",
    ),
)


def class_names(bounds: Sequence[float]) -> list[str]:
    """The classes' names, e.g. ``["0-5", "5-25", ...]``, as ``cover_class`` gives them."""
    return [class_name(low, high) for low, high in itertools.pairwise(bounds)]


def scale_text(bounds: Sequence[float]) -> str:
    """Which scale ``bounds`` are, in words, with the classes: "the Domin scale (...)"."""
    classes = ", ".join(class_names(bounds))
    for scale in SCALES:
        if tuple(bounds) == scale.bounds:
            return f"the {scale.name} scale ({classes} %; {scale.note})"
    return f"the project's own scale ({classes} %)"


def _number(value: object) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    number = float(value)
    return number if math.isfinite(number) else None


def check_bounds(value: object) -> tuple[float, ...]:
    """``value`` as a scale's edges, or a SeagrassError saying in plain words what is
    wrong with it."""
    if not isinstance(value, list | tuple):
        raise SeagrassError(f"give the class edges as a list of percentages, such as [{EXAMPLE}]")
    edges: list[float] = []
    for place, item in enumerate(value, start=1):
        number = _number(item)
        if number is None:
            raise SeagrassError(f"edge {place} ({item!r}) is not a number of percent")
        edges.append(number)
    bins = len(edges) - 1
    if not MIN_BINS <= bins <= MAX_BINS:
        raise SeagrassError(
            f"{len(edges)} edges make {max(bins, 0)} class{'' if bins == 1 else 'es'}; "
            f"a scale has {MIN_BINS} to "
            f"{MAX_BINS} classes ({MIN_BINS + 1} to {MAX_BINS + 1} edges)"
        )
    if edges[0] != LOWEST_EDGE:
        raise SeagrassError(f"the first edge must be {LOWEST_EDGE:g} %, not {edges[0]:g}")
    if edges[-1] != HIGHEST_EDGE:
        raise SeagrassError(f"the last edge must be {HIGHEST_EDGE:g} %, not {edges[-1]:g}")
    for low, high in itertools.pairwise(edges):
        if high <= low:
            raise SeagrassError(
                f"the edges must increase: {high:g} comes after {low:g}"
                if high < low
                else f"the edge {high:g} comes twice"
            )
    return tuple(edges)
