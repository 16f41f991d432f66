"""``train seaclip``: a subcommand of ``train`` (``ml.cli.train``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from ml.cli.common import (
    add_backbone_argument,
    add_grid_arguments,
    add_run_arguments,
    parse_class_list,
    report_bundle,
    require_data_dir,
    require_positive,
    run_with_progress,
)
from ml.errors import SeagrassError
from ml.options import AUGMENTATIONS, DEFAULT_INIT


def register_seaclip(train_subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = train_subparsers.add_parser(
        "seaclip",
        help="SeaCLIP: per-patch classifier trained on CLIP pseudo-labels (`pseudo-label`)",
        description="Trains a patch classifier on the cells CSV written by "
        "`seagrass pseudo-label` for the same --data folder (ROOT/<Class>/*.jpg, or any "
        "layout with --classes). "
        "Reviewed cells (--cell-labels) override the pseudo-labels of those cells.",
    )
    parser.add_argument("--data", required=True, help="folder with one subfolder per class")
    parser.add_argument("--pseudo-labels", required=True, help="cells CSV from pseudo-label")
    parser.add_argument("--out", required=True, help="model bundle to write")
    parser.add_argument(
        "--init",
        default=DEFAULT_INIT,
        help=f"imagenet (the backbone's packaged ImageNet weights; default {DEFAULT_INIT}), "
        "random, an ImageNet state dict file, an encoder from `train simclr`, or a bundle",
    )
    add_backbone_argument(parser)
    add_grid_arguments(parser, patch_size=64)
    add_run_arguments(parser, epochs=10, lr=1e-4, batch_size=32)
    parser.add_argument("--class-weights", default=None, help="e.g. 1.0,1.5,1.2,1.2")
    parser.add_argument("--classes", default=None, help="class list, background first")
    parser.add_argument("--cell-labels", default=None, help="reviewed cells CSV (overrides)")
    parser.add_argument(
        "--resume-from", default=None, help="fine-tune a trained bundle (strong augmentation)"
    )
    parser.add_argument(
        "--augment",
        choices=AUGMENTATIONS,
        default=None,
        help="training augmentation (default flip; strong with --resume-from)",
    )
    parser.add_argument("--val-images", default=None, help="validation images folder")
    parser.add_argument("--val-labels", default=None, help="validation cells CSV")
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
    if (args.val_images is None) != (args.val_labels is None):
        raise SeagrassError("--val-images and --val-labels go together")
    if Path(args.out).is_dir():
        raise SeagrassError(f"--out is a folder, expected a model file path: {args.out}")
    config = SeaClipConfig(
        init=args.init,
        backbone=args.backbone,
        epochs=args.epochs,
        lr=args.lr,
        batch_size=args.batch_size,
        patch_size=args.patch_size,
        rows=args.rows,
        cols=args.cols,
        classes=parse_class_list(args.classes),
        class_weights=args.class_weights,
        augment=args.augment,
        seed=args.seed,
    )
    bundle = run_with_progress(
        "seaclip",
        train_seaclip,
        data_dir=args.data,
        pseudo_labels=args.pseudo_labels,
        out=args.out,
        config=config,
        cell_labels=args.cell_labels,
        resume_from=args.resume_from,
        resume=args.resume,
        val_images=args.val_images,
        val_labels=args.val_labels,
        device=args.device,
        num_threads=args.threads,
    )
    report_bundle(bundle, args.out)
    return 0
