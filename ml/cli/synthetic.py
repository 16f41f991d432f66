"""``make-synthetic``: write a synthetic survey (and optionally a patch test set)."""

from __future__ import annotations

import argparse
from pathlib import Path

from ml.classes import DEFAULT_CLASSES
from ml.synthetic import make_patch_set, make_survey


def _classes(text: str) -> tuple[str, ...]:
    return tuple(name.strip() for name in text.split(",") if name.strip())


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = subparsers.add_parser(
        "make-synthetic",
        help="write a synthetic survey with true cell labels, for tests and demos",
        description=(
            "Write OUT/images/<Class>/*.png (folder = image-level label), OUT/cells.csv "
            "(true per-cell labels) and, with --patches, a patch test set in OUT/patches."
        ),
    )
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--images", type=int, required=True, help="number of survey images")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--rows", type=int, default=5)
    parser.add_argument("--cols", type=int, default=8)
    parser.add_argument("--cell-width", type=int, default=64, help="cell width in px")
    parser.add_argument("--cell-height", type=int, default=48, help="cell height in px")
    parser.add_argument(
        "--classes",
        type=_classes,
        default=DEFAULT_CLASSES,
        help="comma-separated class list, Background first (default: %(default)s)",
    )
    parser.add_argument(
        "--patches", type=int, default=0, help="also write N patches per class to OUT/patches"
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    survey = make_survey(
        args.out,
        images=args.images,
        seed=args.seed,
        classes=args.classes,
        rows=args.rows,
        cols=args.cols,
        cell_size=(args.cell_width, args.cell_height),
    )
    print(f"wrote {len(survey.image_keys)} images to {survey.root}")
    print(f"wrote true cell labels ({survey.rows} x {survey.cols} grid) to {survey.cells_csv}")
    if args.patches:
        patch_set = make_patch_set(
            args.out / "patches",
            patches_per_class=args.patches,
            seed=args.seed,
            classes=args.classes,
            size=(args.cell_width, args.cell_height),
        )
        print(f"wrote {sum(patch_set.counts.values())} test patches to {patch_set.root}")
    return 0
