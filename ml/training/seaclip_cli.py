"""``train seaclip``: registered into ``train`` through ``ml.cli.train.TRAINER_REGISTRARS``."""

from __future__ import annotations

import argparse
from pathlib import Path

from ml.errors import SeagrassError


def register_seaclip(train_subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from ml.cli.train import add_backbone_argument, add_grid_arguments, add_run_arguments

    parser = train_subparsers.add_parser(
        "seaclip",
        help="SeaCLIP: per-patch classifier trained on CLIP pseudo-labels (`pseudo-label`)",
        description="Trains a ResNet-18 patch classifier on the cells CSV written by "
        "`seagrass pseudo-label` for the same --data folder (ROOT/<Class>/*.jpg, or any "
        "layout with --classes). "
        "Reviewed cells (--cell-labels) override the pseudo-labels of those cells.",
    )
    parser.add_argument("--data", required=True, help="folder with one subfolder per class")
    parser.add_argument("--pseudo-labels", required=True, help="cells CSV from pseudo-label")
    parser.add_argument("--out", required=True, help="model bundle to write")
    parser.add_argument(
        "--init",
        default="random",
        help="random, imagenet (the backbone's packaged ImageNet weights), an ImageNet "
        "state dict file, an encoder from `train simclr`, or a model bundle",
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
        choices=("none", "flips", "strong"),
        default=None,
        help="training augmentation (default flips; strong with --resume-from)",
    )
    parser.add_argument("--val-images", default=None, help="validation images folder")
    parser.add_argument("--val-labels", default=None, help="validation cells CSV")
    parser.set_defaults(func=run_seaclip)


def run_seaclip(args: argparse.Namespace) -> int:
    from ml.cli.train import require_data_dir, require_positive, run_with_progress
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
    classes = [c.strip() for c in args.classes.split(",")] if args.classes else None
    bundle = run_with_progress(
        "seaclip",
        train_seaclip,
        data_dir=args.data,
        pseudo_labels=args.pseudo_labels,
        out=args.out,
        init=args.init,
        backbone=args.backbone,
        epochs=args.epochs,
        lr=args.lr,
        batch_size=args.batch_size,
        patch_size=args.patch_size,
        rows=args.rows,
        cols=args.cols,
        classes=classes,
        class_weights=args.class_weights,
        cell_labels=args.cell_labels,
        resume_from=args.resume_from,
        resume=args.resume,
        augment=args.augment,
        val_images=args.val_images,
        val_labels=args.val_labels,
        seed=args.seed,
        device=args.device,
        num_threads=args.threads,
    )
    for warning in bundle.meta.provenance.get("warnings", []):
        print(f"warning: {warning}")
    history = bundle.meta.provenance.get("history") or [{}]
    loss = history[-1].get("loss")
    print(f"saved {args.out}" + (f" (final loss {loss:.4f})" if isinstance(loss, float) else ""))
    return 0
