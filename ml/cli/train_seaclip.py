"""``train seaclip``: a subcommand of ``train`` (``ml.cli.train``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from ml.cli.common import (
    BUNDLE_OUT_HELP,
    add_classifier_arguments,
    add_dataset_command,
    add_grid_arguments,
    classifier_fields,
    require_data_dir,
    require_positive,
    train_classifier,
)
from ml.errors import SeagrassError
from ml.options import AUGMENTATIONS, DEFAULT_INIT


def register_seaclip(train_subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = add_dataset_command(
        train_subparsers,
        "seaclip",
        help="SeaCLIP: per-patch classifier trained on CLIP pseudo-labels (`pseudo-label`)",
        description="Trains a patch classifier on the cells CSV that `seagrass pseudo-label` "
        "wrote for the same --data folder (any layout once --classes names the classes); "
        "reviewed cells (--cell-labels) override their pseudo-labels.",
        out_help=BUNDLE_OUT_HELP,
    )
    parser.add_argument("--pseudo-labels", required=True, help="cells CSV from pseudo-label")
    add_classifier_arguments(parser, init=DEFAULT_INIT, epochs=10, lr=1e-4, batch_size=32)
    add_grid_arguments(parser, patch_size=64)
    parser.add_argument(
        "--augment",
        choices=AUGMENTATIONS,
        default=None,
        help="training augmentation (default flip; strong with --resume-from)",
    )
    parser.set_defaults(func=run_seaclip)


def run_seaclip(args: argparse.Namespace) -> int:
    from ml.training.config import SeaClipConfig
    from ml.training.seaclip import train_seaclip

    require_data_dir(args.data)
    require_positive(
        epochs=args.epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        patch_size=args.patch_size,
        threads=args.threads,
    )
    for flag, value in (
        ("--pseudo-labels", args.pseudo_labels),
        ("--cell-labels", args.cell_labels),
    ):
        if value is not None and not Path(value).is_file():
            raise SeagrassError(f"{flag} file not found: {value}")
    if Path(args.out).is_dir():
        raise SeagrassError(f"--out is a folder, expected a model file path: {args.out}")
    config = SeaClipConfig(**classifier_fields(args), augment=args.augment)
    return train_classifier(
        "seaclip", train_seaclip, args, pseudo_labels=args.pseudo_labels, config=config
    )
