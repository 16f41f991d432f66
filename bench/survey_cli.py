"""The command line both survey generators share: write a survey into a new folder."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ml.synthetic import SyntheticSurvey


def survey_main(
    argv: list[str] | None,
    description: str,
    make: Callable[..., SyntheticSurvey],
    cell_px: int,
) -> int:
    """Parse ``argv`` and call ``make(out, images=, seed=, rows=, cols=, cell_px=)``."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("out", type=Path, help="new folder to write")
    parser.add_argument("--images", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--rows", type=int, default=5)
    parser.add_argument("--cols", type=int, default=8)
    parser.add_argument("--cell-px", type=int, default=cell_px)
    args = parser.parse_args(argv)
    options: dict[str, Any] = {
        "images": args.images,
        "seed": args.seed,
        "rows": args.rows,
        "cols": args.cols,
        "cell_px": args.cell_px,
    }
    survey = make(args.out, **options)
    print(f"{len(survey.image_keys)} images under {survey.root}, cells in {survey.cells_csv}")
    return 0
