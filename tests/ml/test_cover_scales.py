"""Cover-class scales: a project's own edges bin cover, and bad edges are refused in words."""

from __future__ import annotations

import math

import pytest

from ml.cover_scales import SCALES, check_bounds, class_names, scale_text
from ml.cover_stats import DEFAULT_COVER_CLASSES, cover_class
from ml.errors import SeagrassError

OWN = (0.0, 10.0, 30.0, 70.0, 100.0)


def test_cover_class_on_a_scale_of_its_own() -> None:
    got = [cover_class(v, OWN) for v in (0, 10, 10.01, 30, 69.9, 70.5, 100)]
    assert got == ["0-10", "0-10", "10-30", "10-30", "30-70", "70-100", "70-100"]
    assert class_names(OWN) == ["0-10", "10-30", "30-70", "70-100"]
    fine = (0, 0.5, 1, 100)
    assert cover_class(0.7, fine) == "0.5-1" and class_names(fine)[0] == "0-0.5"


def test_the_scale_says_which_it_is() -> None:
    assert scale_text(DEFAULT_COVER_CLASSES).startswith("the Braun-Blanquet scale (0-5, 5-25,")
    assert scale_text(OWN) == "the project's own scale (0-10, 10-30, 30-70, 70-100 %)"
    domin = next(s for s in SCALES if s.key == "domin")
    assert class_names(domin.bounds)[-2:] == ["75-90", "90-100"]
    for scale in SCALES:  # every preset keeps the rules a project's own scale keeps
        assert check_bounds(list(scale.bounds)) == scale.bounds


def test_good_edges_are_kept() -> None:
    assert check_bounds([0, 10, 30, 70, 100]) == OWN
    assert check_bounds((0, 0.5, 100)) == (0.0, 0.5, 100.0)


@pytest.mark.parametrize(
    ("value", "words"),
    [
        ("0, 10, 100", "as a list of percentages"),
        ({"a": 1}, "as a list of percentages"),
        ([0, "10", 100], "edge 2 ('10') is not a number"),
        ([0, True, 100], "edge 2 (True) is not a number"),
        ([0, math.nan, 100], "edge 2 (nan) is not a number"),
        ([0, math.inf, 100], "is not a number"),
        ([0, None, 100], "edge 2 (None)"),
        ([0, 100], "2 edges make 1 class; a scale has 2 to 10 classes"),
        ([], "0 edges make 0 classes"),
        (list(range(0, 101, 5)), "21 edges make 20 classes"),
        ([5, 25, 100], "the first edge must be 0 %, not 5"),
        ([0, 25, 90], "the last edge must be 100 %, not 90"),
        ([0, 50, 30, 100], "the edges must increase: 30 comes after 50"),
        ([0, 30, 30, 100], "the edge 30 comes twice"),
    ],
)
def test_bad_edges_are_refused_in_words(value: object, words: str) -> None:
    with pytest.raises(SeagrassError) as err:
        check_bounds(value)
    assert words in str(err.value), str(err.value)
