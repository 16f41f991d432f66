"""The prediction record of one image: its grid, class probabilities and JSON form.

The JSON form, one object per image, patches in row-major order:
``{"image", "width", "height", "rows", "cols", "classes", "patches": [{"row", "col",
"x", "y", "w", "h", "label", "probs"}], "novelty"}``; ``novelty`` (see ml.novelty) is
there when the predictor measured it.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from ml.calibration import apply_temperature
from ml.errors import SeagrassError
from ml.grid import Cell, grid_cells

PROB_DECIMALS = 6


@dataclass
class ImagePrediction:
    """Ensemble probabilities per cell, plus each model's own probabilities."""

    image: str
    width: int
    height: int
    rows: int
    cols: int
    classes: list[str]
    cells: list[Cell]
    probs: np.ndarray  # (rows * cols, C) float, row-major, rows sum to 1
    model_probs: dict[str, np.ndarray] = field(default_factory=dict)
    # How unlike the training photos this photo is (ml.novelty); None when not measured.
    novelty: dict[str, Any] | None = None

    def __post_init__(self) -> None:
        expected = (self.rows * self.cols, len(self.classes))
        if self.probs.shape != expected or len(self.cells) != expected[0]:
            raise ValueError(
                f"prediction for a {self.rows} x {self.cols} grid and {len(self.classes)} "
                f"classes needs probs of shape {expected}, got {self.probs.shape} "
                f"and {len(self.cells)} cells"
            )

    @property
    def labels(self) -> np.ndarray:
        """Index of the most probable class per cell, (rows * cols,)."""
        return np.asarray(self.probs.argmax(axis=1))

    def at_temperature(self, temperature: float) -> ImagePrediction:
        """The same map with its probabilities restated at a fitted temperature
        (ml.calibration); each model's own probabilities are left as they were."""
        if temperature == 1.0:
            return self
        return replace(self, probs=apply_temperature(self.probs, temperature))

    @property
    def label_names(self) -> list[str]:
        return [self.classes[index] for index in self.labels]

    def grid_labels(self) -> np.ndarray:
        """Class indices as a (rows, cols) array."""
        return self.labels.reshape(self.rows, self.cols)

    def to_json(self) -> dict[str, Any]:
        labels = self.labels
        record: dict[str, Any] = {
            "image": self.image,
            "width": self.width,
            "height": self.height,
            "rows": self.rows,
            "cols": self.cols,
            "classes": list(self.classes),
            "patches": [
                {
                    **cell.to_dict(),
                    "label": self.classes[int(labels[index])],
                    "probs": [round(float(p), PROB_DECIMALS) for p in self.probs[index]],
                }
                for index, cell in enumerate(self.cells)
            ],
        }
        if self.novelty is not None:
            record["novelty"] = self.novelty
        return record

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> ImagePrediction:
        """Rebuild a prediction from ``to_json`` output (per-model probs are not kept)."""
        try:
            rows, cols = int(data["rows"]), int(data["cols"])
            width, height = int(data["width"]), int(data["height"])
            classes = [str(name) for name in data["classes"]]
            patches = data["patches"]
            cells = [
                Cell(
                    row=int(p["row"]),
                    col=int(p["col"]),
                    x=int(p["x"]),
                    y=int(p["y"]),
                    w=int(p["w"]),
                    h=int(p["h"]),
                )
                for p in patches
            ]
            probs = np.asarray([p["probs"] for p in patches], dtype=np.float64)
            image = str(data["image"])
            novelty = data.get("novelty")
        except (KeyError, TypeError, ValueError) as exc:
            raise SeagrassError(f"not a valid prediction record: {exc!r}") from exc
        if probs.shape != (len(cells), len(classes)):
            raise SeagrassError(
                f"prediction record: probs of shape {probs.shape} for {len(cells)} patches "
                f"and {len(classes)} classes"
            )
        if cells != grid_cells(width, height, rows, cols):
            raise SeagrassError("prediction record: patches do not form its rows x cols grid")
        return cls(
            image=image,
            width=width,
            height=height,
            rows=rows,
            cols=cols,
            classes=classes,
            cells=cells,
            probs=probs,
            novelty=novelty if isinstance(novelty, dict) else None,
        )
