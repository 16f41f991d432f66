"""The default class list (DeepSeagrass) and the class weights of the training losses.

Class 0 is always the background class. Everything that needs the default classes (the
library, the service's new projects, the synthetic surveys) reads them here.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from ml.errors import TrainingError

# DeepSeagrass's classes, and the paper's class weights for them.
DEFAULT_CLASSES: tuple[str, ...] = ("Background", "Ferny", "Rounded", "Strappy")
DEFAULT_CLASS_WEIGHTS = (1.0, 1.5, 1.2, 1.2)
# The group of every class but the background, whose cover is the seagrass cover.
ALL_SEAGRASS = "All seagrass"


def default_class_weights(classes: Sequence[str]) -> list[float]:
    """The paper's weights for its four classes; 1.0 background and 1.2 otherwise."""
    if tuple(classes) == DEFAULT_CLASSES:
        return list(DEFAULT_CLASS_WEIGHTS)
    return [1.0] + [1.2] * (len(classes) - 1)


def parse_class_weights(text: str | Sequence[float] | None, classes: Sequence[str]) -> list[float]:
    """``"1.0,1.5,1.2,1.2"`` (or a list) checked against the class list; None = default."""
    if text is None:
        return default_class_weights(classes)
    if isinstance(text, str):
        try:
            weights = [float(part) for part in text.split(",") if part.strip()]
        except ValueError as exc:
            raise TrainingError(f"class weights must be comma-separated numbers: {text!r}") from exc
    else:
        weights = [float(w) for w in text]
    if len(weights) != len(classes):
        raise TrainingError(
            f"{len(weights)} class weights given for {len(classes)} classes {list(classes)}"
        )
    if any(not math.isfinite(w) or w <= 0 for w in weights):
        raise TrainingError(f"class weights must be positive numbers: {weights}")
    return weights
