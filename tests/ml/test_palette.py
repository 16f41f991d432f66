"""The one palette: hex for the service and the UI, RGB for the overlay, same order."""

from __future__ import annotations

from ml.classes import DEFAULT_CLASSES
from ml.overlay import BACKGROUND_COLOUR, OKABE_ITO, default_palette
from ml.palette import BACKGROUND_HEX, OKABE_ITO_HEX, default_colours, hex_to_rgb


def test_background_classes_are_grey_and_the_others_take_the_palette_in_turn() -> None:
    classes = ["Background", "A", "other", *(f"C{k}" for k in range(len(OKABE_ITO_HEX)))]
    colours = default_colours(classes)
    assert colours[0] == colours[2] == BACKGROUND_HEX
    assert colours[1] == OKABE_ITO_HEX[0]
    # Past the end of the palette the colours start again.
    assert colours[-1] == OKABE_ITO_HEX[0]
    assert len(set(default_colours(DEFAULT_CLASSES))) == len(DEFAULT_CLASSES)


def test_the_overlay_draws_the_same_colours() -> None:
    assert hex_to_rgb("#E69F00") == (230, 159, 0)
    assert tuple(hex_to_rgb(c) for c in OKABE_ITO_HEX) == OKABE_ITO
    assert hex_to_rgb(BACKGROUND_HEX) == BACKGROUND_COLOUR
    assert default_palette(DEFAULT_CLASSES) == [
        hex_to_rgb(c) for c in default_colours(DEFAULT_CLASSES)
    ]
