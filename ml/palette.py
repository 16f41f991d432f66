"""The class colours: the Okabe-Ito palette, one order for the library, the service and the UI.

Okabe & Ito (2008) stays distinguishable with the common colour-vision deficiencies.
Black is left out (it outlines the overlay's text) and yellow comes last (low contrast
on sand). Background classes get a neutral grey so the seagrass stands out.
"""

from __future__ import annotations

from collections.abc import Sequence

BACKGROUND_HEX = "#999999"
OKABE_ITO_HEX: tuple[str, ...] = (
    "#E69F00",  # orange
    "#56B4E9",  # sky blue
    "#009E73",  # bluish green
    "#D55E00",  # vermillion
    "#0072B2",  # blue
    "#CC79A7",  # reddish purple
    "#F0E442",  # yellow
)
BACKGROUND_NAMES = frozenset({"background", "bg", "none", "other"})


def is_background(name: str) -> bool:
    return name.strip().lower() in BACKGROUND_NAMES


def default_colours(classes: Sequence[str]) -> list[str]:
    """Grey for background classes, Okabe-Ito colours in order for the others."""
    colours: list[str] = []
    next_colour = 0
    for name in classes:
        if is_background(name):
            colours.append(BACKGROUND_HEX)
        else:
            colours.append(OKABE_ITO_HEX[next_colour % len(OKABE_ITO_HEX)])
            next_colour += 1
    return colours


def hex_to_rgb(colour: str) -> tuple[int, int, int]:
    """``"#E69F00"`` as ``(230, 159, 0)``."""
    digits = colour.lstrip("#")
    return (int(digits[0:2], 16), int(digits[2:4], 16), int(digits[4:6], 16))
